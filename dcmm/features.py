"""Per-frame pose features and their exact inverse (README, "Features (how poses are represented)").

A pose vector is built from named segments (sliced by name: :attr:`FeatureSpec.root_slice`,
:attr:`FeatureSpec.joint_slice`, :meth:`FeatureSpec.root_values`, :meth:`FeatureSpec.joint_values`):
- ``root.*`` (6 values, the paper's root): ``vel_x``, ``vel_z`` (horizontal velocity in the root's
  heading frame, file units per frame), ``yaw_rate`` (radians per frame about the up axis Y),
  ``height`` (root Y), ``tilt_x``, ``tilt_z`` (the root rotation left after removing heading);
- ``<Joint>.<axis>``: each rotating non-root joint's Euler angles (radians) in a per-joint order
  chosen on the training data so that the middle angle stays far from +-90 deg (no gimbal lock),
  unwrapped in time and moved to one canonical 360-degree branch per channel; or, with
  ``rotation="6d"``, the first two columns of its rotation matrix (Zhou et al. 2019).
Channels that never move on the training data (hinge axes) are dropped and restored from a stored
constant; the rest are scaled linearly into [-1, 1] with the training split's min/max.

Root decomposition: R_world = R_y(yaw) R_x(tilt_x) R_z(tilt_z) R_ref, where R_ref (fitted) turns
the root's mean "up" axis onto world Y, so both tilts stay small whatever the skeleton's rest frame.
Absolute position and heading are recovered by integrating velocity and yaw rate from a start
``(x, z, yaw)``; see :func:`integrate_root`.
"""
from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from dcmm.errors import DCMMError, InputError, UnknownNameError
from dcmm.io.bvh import Motion, Skeleton
from dcmm.kinematics import local_to_values, motion_to_local, quat_apply, quat_inv, quat_mul

ROOT_CHANNELS = ("vel_x", "vel_z", "yaw_rate", "height", "tilt_x", "tilt_z")
EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
ROT6D_CHANNELS = ("r00", "r10", "r20", "r01", "r11", "r21")  # column-major first two columns
DROP_RANGE = {"euler": np.radians(1.0), "6d": 0.01}  # a channel moving less than this is constant
ORDER_TIE_DEG = 2.0  # keep the file's own order unless another is this much better conditioned


class SkeletonMismatchError(DCMMError, ValueError):
    """A motion or model belongs to a different skeleton (joint names, parents or channels)."""


@dataclass
class FeatureSpec:
    """Everything needed to turn local poses into normalised pose vectors and back."""

    skeleton: Skeleton  # reference skeleton for decoding (bone offsets of one performer)
    reference_values: np.ndarray  # (C_file,) one frame of channel values: source of static channels
    root: int  # index of the moving root joint (``Hips``)
    joints: list[int]  # rotating non-root joints, in feature order
    orders: list[str]  # feature Euler order per joint (unused for 6d)
    rotation: str  # "euler" or "6d"
    fps: float  # frame rate of the features (10 in the paper)
    root_ref: np.ndarray  # (4,) quaternion R_ref of the root decomposition
    branch_centers: np.ndarray  # (3 * len(joints),) canonical branch centre per Euler channel
    keep: np.ndarray  # (D_all,) bool: channels that move and are fed to the networks
    fill: np.ndarray  # (D_all,) value used for dropped channels on decode
    lo: np.ndarray  # (D,) per-channel minimum of the training split (kept channels)
    hi: np.ndarray  # (D,) per-channel maximum
    diagnostics: dict = field(default_factory=dict)  # channel ranges before/after, for summaries

    # ---- channel layout, by name ---------------------------------------------------------------
    @property
    def all_names(self) -> list[str]:
        per_joint = ROT6D_CHANNELS if self.rotation == "6d" else None
        names = [f"root.{c}" for c in ROOT_CHANNELS]
        for j, order in zip(self.joints, self.orders):
            axes = per_joint or tuple(order)
            names += [f"{self.skeleton.names[j]}.{a}" for a in axes]
        return names

    @property
    def joint_width(self) -> int:
        """Channels per rotating joint: 3 Euler angles, or the 6 values of two matrix columns."""
        return len(ROT6D_CHANNELS) if self.rotation == "6d" else 3

    @property
    def all_dim(self) -> int:
        """D_all: channels of a raw vector (root segment, then ``joint_width`` per joint)."""
        return len(ROOT_CHANNELS) + self.joint_width * len(self.joints)

    @property
    def root_slice(self) -> slice:
        """Columns of the root segment (``ROOT_CHANNELS``) in a raw vector ``(..., D_all)``."""
        return slice(0, len(ROOT_CHANNELS))

    @property
    def joint_slice(self) -> slice:
        """Columns of the joint segment (the joints of ``joints``, in order) in a raw vector."""
        return slice(len(ROOT_CHANNELS), self.all_dim)

    def root_values(self, raw) -> dict:
        """Root channels of raw vectors ``(..., D_all)`` (numpy or torch) by name: ``{"vel_x": (...), ...}``."""
        return {c: raw[..., i] for i, c in enumerate(ROOT_CHANNELS)}

    def joint_values(self, raw):
        """Joint segment of raw vectors ``(..., D_all)`` as ``(..., J', joint_width)``."""
        seg = raw[..., self.joint_slice]
        return seg.reshape(tuple(seg.shape[:-1]) + (len(self.joints), self.joint_width))

    @property
    def names(self) -> list[str]:
        """Names of the channels the networks see (kept channels), in order."""
        return [n for n, k in zip(self.all_names, self.keep) if k]

    @property
    def dim(self) -> int:
        return int(self.keep.sum())

    def channel(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise UnknownNameError(f"no feature channel {name!r}") from None

    def joint_channels(self, joint: str) -> list[int]:
        """Indices (into kept channels) of a joint's channels; ``root`` (or the root joint's own
        name, e.g. ``Hips``) for the root segment."""
        if joint == self.skeleton.names[self.root]:
            joint = "root"
        prefix = f"{joint}."
        idx = [i for i, n in enumerate(self.names) if n.startswith(prefix)]
        if not idx and joint != "root" and joint not in self.skeleton.names:
            raise UnknownNameError(f"no joint {joint!r} in the model's skeleton; joints are {self.skeleton.names} "
                                   "(and 'root')")
        return idx

    def joint_mask(self, joints: list[str]) -> np.ndarray:
        """(D,) 0/1 mask of the channels of ``joints`` (a partial key); ValueError if it selects none."""
        mask = np.zeros(self.dim)
        for j in joints:
            try:
                mask[self.joint_channels(j)] = 1.0
            except KeyError as e:
                raise InputError(str(e).strip("'\"")) from None
        if not mask.any():
            raise InputError(f"joints {list(joints)} have no channels the model uses (their channels never move)")
        return mask

    @functools.cached_property
    def parent_world(self) -> tuple[np.ndarray, np.ndarray]:
        """World rotation and position of the root's (static) parent chain, from the reference frame."""
        return _parent_world(self.skeleton, self.reference_values, self.root)

    # ---- scaling ------------------------------------------------------------------------------
    def normalise(self, raw_kept: np.ndarray) -> np.ndarray:
        return 2.0 * (raw_kept - self.lo) / (self.hi - self.lo) - 1.0

    def denormalise(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=np.float64) + 1.0) * 0.5 * (self.hi - self.lo) + self.lo

    def is_angle(self, name: str) -> bool:
        """Whether a channel holds an angle in radians (Euler joints, root yaw rate and tilts)."""
        if name.startswith("root."):
            return name in ("root.yaw_rate", "root.tilt_x", "root.tilt_z")
        return self.rotation == "euler"

    def channel_scale(self) -> np.ndarray:
        """(D,) size of one normalised unit per channel: degrees for angles, else raw units."""
        half = 0.5 * (self.hi - self.lo)
        return np.array([np.degrees(h) if self.is_angle(n) else h for h, n in zip(half, self.names)])

    # ---- serialisation (JSON, travels inside dataset and model files) -------------------------
    def to_dict(self) -> dict:
        return {
            "skeleton": self.skeleton.to_dict(),
            "reference_values": self.reference_values.tolist(),
            "root": self.root, "joints": self.joints, "orders": self.orders,
            "rotation": self.rotation, "fps": self.fps,
            "root_ref": self.root_ref.tolist(), "branch_centers": self.branch_centers.tolist(),
            "keep": self.keep.astype(int).tolist(), "fill": self.fill.tolist(),
            "lo": self.lo.tolist(), "hi": self.hi.tolist(), "names": self.names,
            "diagnostics": self.diagnostics,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureSpec":
        f = lambda k: np.asarray(d[k], dtype=np.float64)  # noqa: E731
        return cls(skeleton=Skeleton.from_dict(d["skeleton"]), reference_values=f("reference_values"),
                   root=int(d["root"]), joints=[int(j) for j in d["joints"]], orders=list(d["orders"]),
                   rotation=d["rotation"], fps=float(d["fps"]), root_ref=f("root_ref"),
                   branch_centers=f("branch_centers"), keep=np.asarray(d["keep"], dtype=bool),
                   fill=f("fill"), lo=f("lo"), hi=f("hi"), diagnostics=d.get("diagnostics", {}))

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def check_skeleton(self, skeleton: Skeleton, what: str = "motion", channels: bool = True) -> None:
        """:class:`SkeletonMismatchError` unless ``skeleton`` has this spec's layout (``channels`` False: joints and parents)."""
        sig = lambda sk: sk.layout_signature() if channels else sk.layout_signature()[:2]  # noqa: E731
        if sig(skeleton) != sig(self.skeleton):
            mine, theirs = self.skeleton.names, skeleton.names
            diff = sorted(set(mine) ^ set(theirs))
            detail = f"joints differ: {diff[:6]}" if diff else "same joints, different parents or channels"
            raise SkeletonMismatchError(
                f"{what} has a different skeleton from the model ({detail}); "
                f"the model expects {len(mine)} joints {mine[:4]}...; retarget the motion or use a model "
                "trained on this skeleton")

    def same_layout(self, other: "FeatureSpec") -> bool:
        """Same skeleton, channels and scaling: normalised vectors of one mean the same in the other."""
        return (self.skeleton.layout_signature() == other.skeleton.layout_signature() and self.names == other.names
                and np.allclose(self.lo, other.lo) and np.allclose(self.hi, other.hi))

    def check_layout(self, other: "FeatureSpec", what: str = "dataset") -> None:
        """Raise :class:`SkeletonMismatchError` unless ``other`` (e.g. a dataset's spec) has this
        spec's skeleton, channels and scaling."""
        self.check_skeleton(other.skeleton, what)
        if not self.same_layout(other):
            raise SkeletonMismatchError(
                f"{what}: same skeleton, but its feature channels or scaling differ from the model's "
                f"({other.dim} vs {self.dim} channels); prepare the data with the model's settings or use its dataset")


# --------------------------------------------------------------------------------------------
# Fitting the representation on training data


def find_moving_root(skeleton: Skeleton, clips: list[tuple[np.ndarray, np.ndarray]]) -> int:
    """First joint (file order) with position channels that actually move; else the first root."""
    for j, chans in enumerate(skeleton.channels):
        if any(c.endswith("position") for c in chans):
            moving = any(lpos.shape[0] and np.ptp(lpos[:, j], axis=0).max() > 1e-6 for _, lpos in clips)
            if moving:
                return int(j)
    return int(np.flatnonzero(skeleton.parents < 0)[0])


def _descendants(parents: np.ndarray, root: int) -> list[int]:
    inside = np.zeros(len(parents), bool)
    inside[root] = True
    for j, p in enumerate(parents):  # parents come before children in BVH order
        if p >= 0 and inside[p]:
            inside[j] = True
    inside[root] = False
    return list(np.flatnonzero(inside))


def _choose_order(quats: np.ndarray, file_order: str) -> tuple[str, float]:
    """Euler order whose middle angle stays farthest from +-90 deg (99.9th pct of |middle|)."""
    rot = Rotation.from_quat(quats)
    scores = {o: float(np.percentile(np.abs(np.degrees(rot.as_euler(o)[:, 1])), 99.9)) for o in EULER_ORDERS}
    best = min(scores, key=scores.get)
    if file_order in scores and scores[file_order] <= scores[best] + ORDER_TIE_DEG:
        best = file_order
    return best, scores[best]


def _parent_world(skeleton: Skeleton, reference_values: np.ndarray, root: int):
    """World rotation/position of the root's parent, from the (static) reference frame."""
    ref = Motion(skeleton, 1.0, reference_values[None])
    lrot, lpos = motion_to_local(ref)
    p = skeleton.parents[root]
    grot, gpos = np.array([0, 0, 0, 1.0]), np.zeros(3)
    chain = []
    while p >= 0:
        chain.append(p)
        p = skeleton.parents[p]
    for a in reversed(chain):
        gpos = gpos + quat_apply(grot, lpos[0, a])
        grot = quat_mul(grot, lrot[0, a])
    return grot, gpos


def _root_world(spec: FeatureSpec, lrot: np.ndarray, lpos: np.ndarray):
    prot, ppos = spec.parent_world
    r = spec.root
    return quat_mul(prot, lrot[:, r]), ppos + quat_apply(prot, lpos[:, r])


def fit_spec(skeleton: Skeleton, reference_values: np.ndarray, clips: list[tuple[np.ndarray, np.ndarray]],
             fps: float, rotation: str = "euler", max_fit_frames: int = 200_000, seed: int = 0) -> FeatureSpec:
    """Fit the representation (orders, branches, root frame, dropped channels, scaling).

    ``clips``: training clips as local poses ``(lrot (T, J, 4), lpos (T, J, 3))`` at ``fps``.
    """
    if rotation not in DROP_RANGE:
        raise InputError(f"rotation must be 'euler' or '6d', not {rotation!r}")
    root = find_moving_root(skeleton, clips)
    joints = [int(j) for j in _descendants(skeleton.parents, root) if skeleton.rotation_order(j)]
    rng = np.random.default_rng(seed)
    all_rot = np.concatenate([lr for lr, _ in clips])  # (N, J, 4)
    sub = all_rot[rng.choice(len(all_rot), min(len(all_rot), max_fit_frames), replace=False)]

    orders, diag = [], {}
    for j in joints:
        o, score = _choose_order(sub[:, j], skeleton.rotation_order(j))
        orders.append(o if rotation == "euler" else skeleton.rotation_order(j))
        diag[skeleton.names[j]] = {"file_order": skeleton.rotation_order(j), "order": orders[-1],
                                   "middle_p999_deg": score}

    spec = FeatureSpec(skeleton=skeleton, reference_values=np.asarray(reference_values, float), root=root,
                       joints=joints, orders=orders, rotation=rotation, fps=fps,
                       root_ref=np.array([0, 0, 0, 1.0]), branch_centers=np.zeros(3 * len(joints)),
                       keep=np.zeros(0, bool), fill=np.zeros(0), lo=np.zeros(0), hi=np.zeros(0))  # set below

    # R_ref turns the root's mean local "up" direction onto world Y, so tilts stay small.
    up = np.concatenate([quat_apply(quat_inv(_root_world(spec, lr, lp)[0]), np.array([0, 1.0, 0]))
                         for lr, lp in clips]).mean(axis=0)
    spec.root_ref = Rotation.align_vectors([[0, 1.0, 0]], [up / np.linalg.norm(up)])[0].as_quat()

    if rotation == "euler":  # circular mean of each Euler channel = its canonical branch centre
        ang = np.stack([Rotation.from_quat(sub[:, j]).as_euler(o) for j, o in zip(joints, orders)], axis=1)
        spec.branch_centers = np.arctan2(np.sin(ang).mean(0), np.cos(ang).mean(0)).reshape(-1)

    raw = np.concatenate([encode_raw(spec, lr, lp)[0] for lr, lp in clips])  # (N, D_all)
    lo_all, hi_all = np.percentile(raw, 0.1, axis=0), np.percentile(raw, 99.9, axis=0)
    spec.keep = (hi_all - lo_all) >= DROP_RANGE[rotation]
    spec.keep[spec.root_slice] = True  # the root segment always stays
    spec.fill = np.median(raw, axis=0)
    spec.lo, spec.hi = raw[:, spec.keep].min(0), raw[:, spec.keep].max(0)
    spec.hi = np.where(spec.hi - spec.lo < 1e-9, spec.lo + 1e-9, spec.hi)
    spec.diagnostics = {"joints": diag, "channels": _channel_ranges(spec, clips, raw, lo_all, hi_all)}
    return spec


def _channel_ranges(spec, clips, raw, lo_all, hi_all) -> dict:
    """Per channel: 0.1-99.9 pct range in the file's own Euler order (unwrapped) and in features."""
    out = {}
    sk = spec.skeleton
    before = {}
    if spec.rotation == "euler":
        for j in spec.joints:
            o = sk.euler_order(j)
            ang = np.concatenate([np.unwrap(Rotation.from_quat(lr[:, j]).as_euler(o), axis=0) for lr, _ in clips])
            for k, a in enumerate(o):
                before[f"{sk.names[j]}.{a}"] = np.degrees(np.percentile(ang[:, k], [0.1, 99.9]))
    for i, name in enumerate(spec.all_names):
        conv = np.degrees if spec.is_angle(name) else float
        b = before.get(name)  # the same joint and axis in the file's own order, for comparison
        out[name] = {"before": None if b is None else [float(v) for v in b],
                     "after": [float(conv(lo_all[i])), float(conv(hi_all[i]))], "kept": bool(spec.keep[i])}
    return out


# --------------------------------------------------------------------------------------------
# Encoding and decoding


def _yaw_rotate(vx, vz, yaw):
    """Rotate horizontal vectors by ``yaw`` about +Y: R_y(yaw) (x, 0, z)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return c * vx + s * vz, -s * vx + c * vz


def encode_raw(spec: FeatureSpec, lrot: np.ndarray, lpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Raw (unscaled, all channels) features ``(T, D_all)`` and the start ``(x, z, yaw)``."""
    T = lrot.shape[0]
    grot, gpos = _root_world(spec, lrot, lpos)
    rel = quat_mul(grot, quat_inv(spec.root_ref))
    yaw, tilt_x, tilt_z = Rotation.from_quat(rel).as_euler("YXZ").T
    yaw = np.unwrap(yaw)
    d = np.diff(gpos, axis=0)  # (T-1, 3) root displacement between frames
    vx, vz = _yaw_rotate(d[:, 0], d[:, 2], -yaw[:-1])  # into the heading frame of frame t
    rate = np.diff(yaw)
    pad = lambda a: np.concatenate([a, a[-1:]]) if len(a) else np.zeros(T)  # noqa: E731
    root = {"vel_x": pad(vx), "vel_z": pad(vz), "yaw_rate": pad(rate), "height": gpos[:, 1],
            "tilt_x": tilt_x, "tilt_z": tilt_z}
    cols = np.stack([root[c] for c in ROOT_CHANNELS], axis=1)  # (T, 6) the root segment
    if spec.rotation == "6d":
        m = Rotation.from_quat(lrot[:, spec.joints].reshape(-1, 4)).as_matrix().reshape(T, -1, 3, 3)
        joint_cols = m[..., :2].transpose(0, 1, 3, 2).reshape(T, -1)  # (T, 6J): columns 0 and 1
    else:
        joint_cols = np.zeros((T, len(spec.joints), 3))
        for o in set(spec.orders):  # one scipy call per Euler order
            ks = [k for k, oo in enumerate(spec.orders) if oo == o]
            q = lrot[:, [spec.joints[k] for k in ks]].reshape(-1, 4)
            joint_cols[:, ks] = Rotation.from_quat(q).as_euler(o).reshape(T, len(ks), 3)
        joint_cols = np.unwrap(joint_cols, axis=0).reshape(T, -1)  # continuous in time
        centre = spec.branch_centers
        joint_cols += 2 * np.pi * np.round((centre - joint_cols.mean(0)) / (2 * np.pi))  # canonical branch
    raw = np.ascontiguousarray(np.concatenate([cols, joint_cols], axis=1))  # (T, D_all), C order
    return raw, np.array([gpos[0, 0], gpos[0, 2], yaw[0]])


def encode(spec: FeatureSpec, lrot: np.ndarray, lpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised pose vectors ``(T, D)`` in [-1, 1] (on training data) and the start state."""
    raw, start = encode_raw(spec, lrot, lpos)
    return spec.normalise(raw[:, spec.keep]), start


def encode_motion(spec: FeatureSpec, motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """Encode a BVH motion (any frame rate) at the spec's frame rate."""
    from dcmm.kinematics import resample_local

    spec.check_skeleton(motion.skeleton, f"{motion.source}")
    lrot, lpos = resample_local(*motion_to_local(motion), motion.fps, spec.fps)
    return encode(spec, lrot, lpos)


def rot6d_matrix(r6: np.ndarray) -> np.ndarray:
    """Gram-Schmidt on the two stored columns (Zhou et al. 2019), ``[..., 6] -> [..., 3, 3]``;
    :func:`dcmm.features_torch.rot6d_matrix` is the torch twin (tests/test_features.py compares them)."""
    a, b = r6[..., :3], r6[..., 3:]  # columns 0 and 1 (ROT6D_CHANNELS)
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)  # [..., 3, 3], columns x, y, z


def _rot6d_to_quat(r6: np.ndarray) -> np.ndarray:
    """``[..., 6] -> [..., 4]``: the rotation :func:`rot6d_matrix` spans, as a quaternion."""
    return Rotation.from_matrix(rot6d_matrix(r6).reshape(-1, 3, 3)).as_quat().reshape(r6.shape[:-1] + (4,))


def integrate_root(root: dict, start=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Heading ``(T,)`` and world root position ``(T, 3)`` from named root channels (``(T,)`` each),
    from ``start = (x, z, yaw)``: yaw_0 = start yaw, yaw_{t+1} = yaw_t + yaw_rate_t ; p_{t+1} = p_t +
    R_y(yaw_t) v_t. :func:`dcmm.features_torch.integrate_root` is the torch twin (start 0)."""
    x0, z0, yaw0 = start
    yaw = yaw0 + np.concatenate([[0.0], np.cumsum(root["yaw_rate"][:-1])])
    dx, dz = _yaw_rotate(root["vel_x"], root["vel_z"], yaw)
    px = x0 + np.concatenate([[0.0], np.cumsum(dx[:-1])])
    pz = z0 + np.concatenate([[0.0], np.cumsum(dz[:-1])])
    return yaw, np.stack([px, root["height"], pz], axis=1)


def decode_raw(spec: FeatureSpec, raw: np.ndarray, start=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Local poses ``(T, J, 4)``, ``(T, J, 3)`` from raw features, integrating the root from ``start``
    (:func:`integrate_root`)."""
    T = raw.shape[0]
    ref = Motion(spec.skeleton, 1.0, spec.reference_values[None])
    lrot0, lpos0 = motion_to_local(ref)
    lrot, lpos = np.repeat(lrot0, T, axis=0), np.repeat(lpos0, T, axis=0)
    root = spec.root_values(raw)
    yaw, gpos = integrate_root(root, start)
    rel = Rotation.from_euler("YXZ", np.stack([yaw, root["tilt_x"], root["tilt_z"]], axis=1)).as_quat()
    grot = quat_mul(rel, spec.root_ref)
    prot, ppos = spec.parent_world
    lrot[:, spec.root] = quat_mul(quat_inv(prot), grot)
    lpos[:, spec.root] = quat_apply(quat_inv(prot), gpos - ppos)
    seg = spec.joint_values(raw)  # (T, J', 3 or 6)
    if spec.rotation == "6d":
        lrot[:, spec.joints] = _rot6d_to_quat(seg)
    else:
        for o in set(spec.orders):
            ks = [k for k, oo in enumerate(spec.orders) if oo == o]
            q = Rotation.from_euler(o, seg[:, ks].reshape(-1, 3)).as_quat()
            lrot[:, [spec.joints[k] for k in ks]] = q.reshape(T, len(ks), 4)
    return lrot, lpos


def decode_normalised(spec: FeatureSpec, x: np.ndarray, start=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Local poses from normalised pose vectors ``(T, D)``; dropped channels get their constant."""
    x = np.asarray(x, dtype=np.float64)
    raw = np.broadcast_to(spec.fill, (x.shape[0], spec.fill.shape[0])).copy()
    raw[:, spec.keep] = spec.denormalise(x)
    return decode_raw(spec, raw, start)
