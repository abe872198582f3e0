"""Exact keys by motion warping (displacement mapping: Witkin & Popovic 1995, Lee & Shin 1999).

The latent search meets key poses closely, not exactly: a pose outside the training range (other
performers, poses bent by hand) is beyond any output of the generator. The clip the user gets is
therefore warped after decoding, at the OUTPUT frame rate (after clean-up and resampling), by a
smooth displacement that makes every key hold exactly at its landed frame:

    q'_j(t) = exp(d_j(t)) q_j(t)                        each pinned non-root joint j (local rotation)
    R'(t)   = R_y(yaw(t)) exp(d_tilt(t)) T(t) R_ref     the root: heading kept, tilt T warped
    p'(t)   = p(t) + d_p(t)                             the root position (height; x, z for position keys)

``d_j`` are rotation vectors (axis * angle, radians, in the parent's frame): offsets of rotations, not
of Euler numbers, so no wrap can blow up. Per channel, with keys at output frames t_1 < ... < t_m and
offsets delta_i = log(target_i current(t_i)^-1), the offset curve is

    t_i <= t <= t_{i+1}:  d(t) = delta_i + s(u) (delta_{i+1} - delta_i),   u = (t - t_i) / (t_{i+1} - t_i)
    t < t_1:              d(t) = delta_1 s(1 - (t_1 - t) / L)   (0 beyond L frames), the same after t_m
    s(u) = 6 u^5 - 15 u^4 + 10 u^3   (smootherstep: s(0) = 0, s(1) = 1, s' = s'' = 0 at both ends)

so d is C2, meets every delta_i exactly, and is a convex combination of two neighbouring offsets:
it never exceeds the largest offset (cubic splines through close keys overshoot without bound;
linear offsets are C0 and add jerk at each key). ``L`` (``WarpConfig.fade``) lets the offset fade
out beyond the first and last key so that the rest of the clip stays the generator's.

Joint-position keys: a position key on the root moves the root path; on another joint the analytic
two-bone solver of :mod:`dcmm.cleanup` (grandparent -> parent -> joint) gives the chain's rotations
at the key frame, warped in with the same curve (a second pass that holds the other keys); where the
target is out of reach the closest pose is kept and the remaining distance reported.
Root velocity and yaw-rate channels of a pose key are the generator's: they fix where the clip goes,
not the pose. Shapes and quaternions (scalar-last) follow :mod:`dcmm.kinematics`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from dcmm.errors import InputError
from dcmm.features import FeatureSpec, decode_normalised
from dcmm.kinematics import forward_kinematics, quat_apply, quat_inv, quat_mul, rotation_angle_deg

KERNELS = ("smootherstep", "linear")


@dataclass
class WarpConfig:
    fade: float = 1.0  # seconds over which an offset fades out before the first / after the last key
    #                    (about one step cycle: short fades add acceleration, long ones move more of the clip)
    kernel: str = "smootherstep"  # "smootherstep" (C2, the default) or "linear" (C0, for comparison only)


@dataclass
class Pin:
    """What one key pins at one output frame (targets in the decoded clip's own world frame)."""

    frame: int  # output frame
    label: str = ""
    rot: dict[int, np.ndarray] = field(default_factory=dict)  # non-root joint -> target local quaternion (4,)
    tilt: np.ndarray | None = None  # (4,) target root tilt T = R_y(-yaw) R_root R_ref^-1
    height: float | None = None  # target root height (world y)
    root_xz: np.ndarray | None = None  # (2,) target root x, z (a position key on the root)
    ik: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (joint, world target (3,)) position keys


@dataclass
class KeyReport:
    label: str
    frame: int  # output frame where the key holds
    error_before_deg: float  # mean angle between the pinned rotations and their targets before the warp
    error_after_deg: float  # the same after (0 up to rounding)
    max_error_after_deg: float  # largest pinned-rotation error after the warp
    height_before_cm: float  # |root height - target| before (NaN: no height pinned)
    height_after_cm: float
    position_before_cm: float  # largest joint-position key distance before (NaN: none)
    position_after_cm: float  # after: > 0 only where a target is out of reach
    max_offset_deg: float  # largest rotation offset this key needed
    jerk_added_pct: float  # mean world joint jerk within +-fade of the key, warped over raw, minus 100 %

    def to_json(self) -> dict:
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in vars(self).items()}


@dataclass
class WarpReport:
    keys: list[KeyReport]
    jerk_added_pct: float  # whole clip: mean world joint jerk warped over raw, minus 100 %
    max_offset_deg: float  # largest rotation offset of any joint at any frame
    fps: float  # output frame rate the warp ran at

    def to_json(self) -> dict:
        return {"keys": [k.to_json() for k in self.keys], "jerk_added_pct": self.jerk_added_pct,
                "max_offset_deg": self.max_offset_deg, "fps": self.fps}


# ---- the offset curve ---------------------------------------------------------------------------


def blend(u: np.ndarray, kernel: str = "smootherstep") -> np.ndarray:
    """The blending kernel s(u) on [0, 1] (clipped outside)."""
    u = np.clip(u, 0.0, 1.0)
    if kernel == "smootherstep":
        return u * u * u * (u * (6.0 * u - 15.0) + 10.0)
    if kernel == "linear":
        return u
    raise InputError(f"warp kernel must be one of {KERNELS}, not {kernel!r}")


def offset_curve(F: int, frames: list[int], offsets: np.ndarray, fade: float, kernel: str = "smootherstep") -> np.ndarray:
    """(F, C) displacement through ``offsets`` (M, C) at increasing ``frames`` (M,), fading to zero
    over ``fade`` frames beyond the first and last (see the module docstring)."""
    t = np.arange(F, dtype=np.float64)
    d = np.zeros((F, offsets.shape[1]))
    f0, f1 = frames[0], frames[-1]
    L = max(float(fade), 1e-9)
    before, after = t < f0, t > f1
    d[before] = blend(1.0 - (f0 - t[before]) / L, kernel)[:, None] * offsets[0]
    d[after] = blend(1.0 - (t[after] - f1) / L, kernel)[:, None] * offsets[-1]
    for i in range(len(frames) - 1):
        a, b = frames[i], frames[i + 1]
        inside = (t >= a) & (t <= b)
        s = blend((t[inside] - a) / (b - a), kernel)[:, None]
        d[inside] = offsets[i] + s * (offsets[i + 1] - offsets[i])
    d[f1] = offsets[-1]
    return d


# ---- root decomposition -------------------------------------------------------------------------


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    return Rotation.from_euler("Y", np.asarray(yaw)[:, None]).as_quat()


def root_state(spec: FeatureSpec, lrot: np.ndarray, lpos: np.ndarray):
    """Root yaw (T,), tilt quaternions T (T, 4) and world position (T, 3) of local poses (T, J, ...)."""
    prot, ppos = spec.parent_world
    grot = quat_mul(prot, lrot[:, spec.root])
    rel = quat_mul(grot, quat_inv(spec.root_ref))
    yaw = Rotation.from_quat(rel).as_euler("YXZ")[:, 0]
    tilt = quat_mul(quat_inv(_yaw_quat(yaw)), rel)
    return yaw, tilt, ppos + quat_apply(prot, lpos[:, spec.root])


def _set_root(spec: FeatureSpec, lrot, lpos, yaw, tilt, gpos) -> None:
    """Write a root given as yaw, tilt and world position back into local poses (in place)."""
    prot, ppos = spec.parent_world
    grot = quat_mul(quat_mul(_yaw_quat(yaw), tilt), spec.root_ref)
    lrot[:, spec.root] = quat_mul(quat_inv(prot), grot)
    lpos[:, spec.root] = quat_apply(quat_inv(prot), gpos - ppos)


# ---- keys -> pins -------------------------------------------------------------------------------


def key_joints(spec: FeatureSpec, key) -> tuple[list[int], bool]:
    """Non-root joints a pose key pins and whether it pins the root (height and tilt)."""
    sk = spec.skeleton
    root_names = ("root", sk.names[spec.root])
    if key.joints:
        names = set(key.joints)
        return [j for j in spec.joints if sk.names[j] in names], bool(names & set(root_names))
    if key.mask is not None:
        m = np.asarray(key.mask) > 0
        joints = [j for j in spec.joints if m[spec.joint_channels(sk.names[j])].any()]
        return joints, bool(m[spec.joint_channels("root")].any())
    return list(spec.joints), True


def key_target_pose(spec: FeatureSpec, key) -> tuple[np.ndarray, np.ndarray]:
    """(J, 4), (J, 3) local pose a pose key asks for: its source frame, or its decoded pose vector."""
    if key.local_rot is not None:
        lpos = key.local_pos if key.local_pos is not None else spec.skeleton.offsets
        return np.asarray(key.local_rot, np.float64), np.asarray(lpos, np.float64)
    lrot, lpos = decode_normalised(spec, np.asarray(key.pose)[None])
    return lrot[0], lpos[0]


def output_frame(frame: int, clip_fps: float, out_fps: float, F: int) -> int:
    """The output frame at the time of clip frame ``frame`` (nearest where the rates do not divide)."""
    return int(min(max(round(frame * out_fps / clip_fps), 0), F - 1))


def pins_from_keys(spec: FeatureSpec, keys: list, key_frames: list[int], out_fps: float, F: int) -> list[Pin]:
    """One pin per key at its landed frame (clip frames at the model's rate -> output frames)."""
    pins = []
    for k, f in zip(keys, key_frames):
        pin = Pin(frame=output_frame(int(f), spec.fps, out_fps, F), label=k.label)
        if k.pose is None:  # joint-position key
            j = spec.skeleton.index(k.joint)
            target = np.asarray(k.position, np.float64)
            if j == spec.root:
                pin.height, pin.root_xz = float(target[1]), target[[0, 2]]
            else:
                pin.ik.append((j, target))
        else:
            lrot, lpos = key_target_pose(spec, k)
            joints, root = key_joints(spec, k)
            pin.rot = {j: lrot[j] for j in joints}
            if root:
                _, tilt, gpos = root_state(spec, lrot[None], lpos[None])
                pin.tilt, pin.height = tilt[0], float(gpos[0, 1])
        pins.append(pin)
    return pins


# ---- the warp -----------------------------------------------------------------------------------


def _rotvec_between(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rotation vector of target * current^-1 (the left offset taking current onto target)."""
    return Rotation.from_quat(quat_mul(target, quat_inv(current))).as_rotvec()


def _curves(F: int, constraints: dict, fade: float, kernel: str) -> dict:
    """Per channel, the offset curve through its (frame, offset) constraints; the later of two at one
    frame wins."""
    out = {}
    for ch, items in constraints.items():
        by_frame = {}
        for f, v in items:  # a later item overwrites an earlier one at its frame
            by_frame[f] = v
        if not by_frame:
            continue
        frames = sorted(by_frame)
        out[ch] = offset_curve(F, frames, np.stack([np.atleast_1d(by_frame[f]) for f in frames]), fade, kernel)
    return out


def _warp_pass(spec: FeatureSpec, lrot, lpos, constraints_of, fade: float, kernel: str):
    """One warp of local poses: ``constraints_of(lrot, lpos)`` gives {channel: [(frame, offset)]} with
    channels ("rot", j), "tilt", "height", "xz". Returns new arrays and the curves."""
    F = lrot.shape[0]
    curves = _curves(F, constraints_of(lrot, lpos), fade, kernel)
    lrot, lpos = lrot.copy(), lpos.copy()
    for ch, d in curves.items():
        if isinstance(ch, tuple):  # ("rot", j)
            j = ch[1]
            lrot[:, j] = quat_mul(Rotation.from_rotvec(d).as_quat(), lrot[:, j])
    if {"tilt", "height", "xz"} & curves.keys():
        yaw, tilt, gpos = root_state(spec, lrot, lpos)
        if "tilt" in curves:
            tilt = quat_mul(Rotation.from_rotvec(curves["tilt"]).as_quat(), tilt)
        if "height" in curves:
            gpos[:, 1] += curves["height"][:, 0]
        if "xz" in curves:
            gpos[:, [0, 2]] += curves["xz"]
        _set_root(spec, lrot, lpos, yaw, tilt, gpos)
    return lrot, lpos, curves


def _pose_constraints(spec: FeatureSpec, pins: list[Pin]):
    def constraints_of(lrot, lpos):
        _, tilt, gpos = root_state(spec, lrot, lpos)
        c: dict = {}
        for p in pins:
            f = p.frame
            for j, q in p.rot.items():
                c.setdefault(("rot", j), []).append((f, _rotvec_between(q, lrot[f, j])))
            if p.tilt is not None:
                c.setdefault("tilt", []).append((f, _rotvec_between(p.tilt, tilt[f])))
            if p.height is not None:
                c.setdefault("height", []).append((f, np.array([p.height - gpos[f, 1]])))
            if p.root_xz is not None:
                c.setdefault("xz", []).append((f, p.root_xz - gpos[f, [0, 2]]))
        return c
    return constraints_of


def chain_of(spec: FeatureSpec, joint: int):
    """The two-bone chain (grandparent, parent, joint) that moves ``joint``, as a leg-IK LegChain."""
    from dcmm.legik import LegChain

    par = spec.skeleton.parents
    p = par[joint]
    g = par[p] if p >= 0 else -1
    if p < 0 or g < 0 or p == spec.root or g == spec.root:
        raise InputError(f"joint-position key on {spec.skeleton.names[joint]!r}: exact positions need two joints "
                         "between it and the root (a hand, foot or head); use a pose key for it")
    return LegChain(hip=g, knee=p, ankle=joint, toe=-1)


def _ik_constraints(spec: FeatureSpec, pins: list[Pin]):
    """Second pass: each position key's chain rotations from the two-bone solver at its frame; the
    chain joints hold (zero offset) at every other pin's frame so that the first pass stays exact."""
    from dcmm.legik import solve_leg_ik

    def constraints_of(lrot, lpos):
        c: dict = {}
        for p in pins:
            for j, target in p.ik:
                ch = chain_of(spec, j)
                f = p.frame
                new = solve_leg_ik(spec.skeleton.parents, lrot[f:f + 1], lpos[f:f + 1], ch, target[None])[0]
                for jj in (ch.hip, ch.knee, ch.ankle):
                    c.setdefault(("rot", jj), []).append((f, _rotvec_between(new[jj], lrot[f, jj])))
        held = {f for f in (p.frame for p in pins if p.rot or p.tilt is not None)}
        for ch, items in c.items():
            mine = {f for f, _ in items}
            items[:0] = [(f, np.zeros(3)) for f in sorted(held - mine)]  # ahead: a position key at f wins
        return c
    return constraints_of


def _pin_errors(spec: FeatureSpec, p: Pin, lrot, lpos) -> tuple[float, float, float, float]:
    """(mean rotation error deg, max deg, height error cm, largest position error cm) of a pin."""
    f = p.frame
    errs = [float(rotation_angle_deg(lrot[f, j], q)) for j, q in p.rot.items()]
    _, tilt, gpos = root_state(spec, lrot[f:f + 1], lpos[f:f + 1])
    if p.tilt is not None:
        errs.append(float(rotation_angle_deg(tilt[0], p.tilt)))
    height = abs(gpos[0, 1] - p.height) if p.height is not None else float("nan")
    dists = []
    if p.root_xz is not None:
        dists.append(float(np.linalg.norm(gpos[0, [0, 2]] - p.root_xz)))
    if p.ik:
        gp = forward_kinematics(spec.skeleton.parents, lrot[f], lpos[f])[1]
        dists += [float(np.linalg.norm(gp[j] - t)) for j, t in p.ik]
    mean = float(np.mean(errs)) if errs else float("nan")
    return mean, (max(errs) if errs else float("nan")), float(height), (max(dists) if dists else float("nan"))


def joint_jerk(spec: FeatureSpec, lrot: np.ndarray, lpos: np.ndarray, fps: float) -> np.ndarray:
    """(F - 3,) mean world-space joint jerk (cm/s^3) per frame."""
    gpos = forward_kinematics(spec.skeleton.parents, lrot, lpos)[1]
    return np.linalg.norm(np.diff(gpos, n=3, axis=0), axis=-1).mean(-1) * fps ** 3


def _added_pct(raw: np.ndarray, warped: np.ndarray) -> float:
    base = float(raw.mean()) if len(raw) else 0.0
    return 100.0 * (float(warped.mean()) - base) / base if base > 1e-9 else 0.0


def warp_to_pins(spec: FeatureSpec, lrot: np.ndarray, lpos: np.ndarray, fps: float, pins: list[Pin],
                 cfg: WarpConfig | None = None) -> tuple[np.ndarray, np.ndarray, WarpReport]:
    """Warp local poses (F, J, 4), (F, J, 3) at ``fps`` so that every pin holds; returns new arrays
    and the report."""
    cfg = WarpConfig() if cfg is None else cfg
    if cfg.kernel not in KERNELS:
        raise InputError(f"warp kernel must be one of {KERNELS}, not {cfg.kernel!r}")
    fade = cfg.fade * fps
    w_rot, w_pos, curves = _warp_pass(spec, lrot, lpos, _pose_constraints(spec, pins), fade, cfg.kernel)
    passes = [curves]
    if any(p.ik for p in pins):
        w_rot, w_pos, more = _warp_pass(spec, w_rot, w_pos, _ik_constraints(spec, pins), fade, cfg.kernel)
        passes.append(more)
    # Size of each rotation offset curve, degrees per frame (F,): joints and the root tilt.
    size = [np.degrees(np.linalg.norm(d, axis=-1)) for c in passes for ch, d in c.items()
            if isinstance(ch, tuple) or ch == "tilt"]
    jr, jw = joint_jerk(spec, lrot, lpos, fps), joint_jerk(spec, w_rot, w_pos, fps)
    reports = []
    for p in pins:
        b, a = _pin_errors(spec, p, lrot, lpos), _pin_errors(spec, p, w_rot, w_pos)
        lo, hi = max(0, int(p.frame - fade)), int(p.frame + fade) + 1
        reports.append(KeyReport(label=p.label, frame=p.frame, error_before_deg=b[0], error_after_deg=a[0],
                                 max_error_after_deg=a[1], height_before_cm=b[2], height_after_cm=a[2],
                                 position_before_cm=b[3], position_after_cm=a[3],
                                 max_offset_deg=float(max((s[p.frame] for s in size), default=0.0)),
                                 jerk_added_pct=_added_pct(jr[lo:hi], jw[lo:hi])))
    report = WarpReport(keys=reports, jerk_added_pct=_added_pct(jr, jw),
                        max_offset_deg=float(max((s.max() for s in size), default=0.0)), fps=fps)
    return w_rot, w_pos, report


def exact_motion(spec: FeatureSpec, x: np.ndarray, keys: list, key_frames: list[int], fps: float | None = None,
                 cleanup: bool = False, cfg: WarpConfig | None = None, source: str = "<generated>"):
    """Decode a clip (T, D) as :func:`dcmm.generate.clip_to_motion` does (clean-up, resampling) and
    warp it at the output rate so that every key holds: (BVH Motion, WarpReport)."""
    cfg = WarpConfig() if cfg is None else cfg
    from dcmm.generate import clip_to_local, local_to_motion

    lrot, lpos, out_fps = clip_to_local(spec, x, fps, cleanup=cleanup)
    pins = pins_from_keys(spec, keys, key_frames, out_fps, lrot.shape[0])
    lrot, lpos, report = warp_to_pins(spec, lrot, lpos, out_fps, pins, cfg)
    return local_to_motion(spec, lrot, lpos, out_fps, source), report
