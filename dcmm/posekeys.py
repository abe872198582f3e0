"""Keys given as raw poses (a DCC's keyframes): every joint's local rotation and the root's location
at a time, met exactly by a generated clip placed where the first key stands.

A DCC client (the Blender add-on, :mod:`dcmm.blender`) has no stored clip to point at: it sends, per
key, a time, the local rotation of every joint and the world position of the model's root joint.
This module turns them into search keys (:class:`dcmm.search.Key`, timed at the model's frame rate)
and, after the search, into the output clip at the client's frame rate:

1. decode the found clip at the output rate (:func:`dcmm.generate.clip_to_local`);
2. place it: one rotation about the vertical and one shift in x, z so that at the first key's frame
   the root's heading and ground position are the first key's (the generator starts every clip at
   x = z = 0, heading 0);
3. warp the root heading through the later keys' headings (a rotation-vector offset curve about Y,
   :func:`dcmm.search.warp.offset_curve`), and every joint, the root tilt, height and ground position
   through all keys (:func:`dcmm.search.warp.warp_to_pins`, root position keys as ``root_xz`` pins), at the
   key's exact output frame ``round(time * out_fps)`` -- keys between the model's frames are met too.

Keys spread over more than one generated clip are searched in segments (:func:`search_segments`):
segment i's clip starts at model frame i (T - overlap) and its first ``overlap`` frames are pinned to
the motion so far (:func:`dcmm.timeline.continuity_keys`, crossfaded by :func:`dcmm.timeline.crossfade_concat`,
the layout of :func:`dcmm.timeline.compose_continuous`); each key goes to the first segment whose clip
holds its frame. The root is stored as velocities, so the joined clip decodes to one continuous root
path, which steps 2 and 3 then place and warp as for one clip.

Rotations: quaternions scalar-last (x, y, z, w), or Euler degrees in each joint's BVH channel order
(intrinsic, as :mod:`dcmm.kinematics` declares). Joints above the model's root (a BVH's fixed
top joint) sit at the model's fixed parent frame; their rotations in a key are not used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from dcmm.errors import InputError
from dcmm.features import FeatureSpec, encode
from dcmm.kinematics import quat_apply, quat_inv
from dcmm.search import Key, SearchConfig, SearchResult, search_keys
from dcmm.timeline import continuity_keys, crossfade_concat
from dcmm.search.warp import WarpConfig, WarpReport, _set_root, key_joints, offset_curve, pins_from_keys, root_state, \
    warp_to_pins

OVERLAP = 4  # model frames a later segment's clip shares with the motion so far (compose_continuous's default:
#              enough frames to carry pose and velocity across the seam, few enough to leave the clip free)
MAX_SEGMENTS = 16  # most segments one request may need: one search each (about 42 s at 10 fps, 30-frame clips)


@dataclass
class PoseKey:
    """One raw-pose key."""

    time: float  # seconds from the start of the generated clip
    lrot: np.ndarray  # (J, 4) local quaternions of every joint of the model's skeleton, scalar-last
    root_pos: np.ndarray  # (3,) world position of the model's root joint (cm, Y up)
    label: str = ""


def rotations_from(spec: FeatureSpec, rotations: dict[str, list[float]], fmt: str, what: str) -> np.ndarray:
    """(J, 4) quaternions from ``{joint name: values}`` with every joint of the model's skeleton;
    ``fmt`` "quaternion" (x, y, z, w) or "euler" (degrees, the joint's BVH channel order)."""
    sk = spec.skeleton
    missing = [n for n in sk.names if n not in rotations]
    unknown = [n for n in rotations if n not in sk.names]
    if missing or unknown:
        raise InputError(f"{what}: rotations must name every joint of the model's skeleton; missing "
                         f"{missing[:5]}{' ...' if len(missing) > 5 else ''}, unknown {unknown[:5]}")
    q = np.zeros((sk.num_joints, 4))
    for j, name in enumerate(sk.names):
        v = np.asarray(rotations[name], np.float64)
        if fmt == "quaternion":
            if v.shape == (4,) and np.isfinite(v).all() and np.abs(v).max() > 0:
                v = v / np.abs(v).max()  # first, so that the norm of [1e200, 0, 0, 1] does not overflow
            if v.shape != (4,) or not np.isfinite(v).all() or np.linalg.norm(v) < 1e-6:
                raise InputError(f"{what}: rotation of {name!r} must be a non-zero quaternion [x, y, z, w]")
            q[j] = v / np.linalg.norm(v)
        else:
            order = sk.euler_order(j) or "ZXY"
            if v.shape != (3,) or not np.isfinite(v).all():
                raise InputError(f"{what}: rotation of {name!r} must be 3 Euler angles in degrees, "
                                 f"order {' '.join(order)}")
            q[j] = Rotation.from_euler(order, v, degrees=True).as_quat()
    return q


def local_pose(spec: FeatureSpec, key: PoseKey) -> tuple[np.ndarray, np.ndarray]:
    """(J, 4), (J, 3) local pose of a key: the skeleton's offsets, the root's translation from its
    world position under the model's fixed parent frame."""
    prot, ppos = spec.parent_world
    lpos = np.array(spec.skeleton.offsets, np.float64)
    lpos[spec.root] = quat_apply(quat_inv(prot), np.asarray(key.root_pos, np.float64) - ppos)
    return np.asarray(key.lrot, np.float64), lpos


def pose_mask(spec: FeatureSpec) -> np.ndarray:
    """(D,) mask of the channels a single pose fixes: all but the root's velocity and yaw rate
    (one pose has no motion; where the clip goes is the generator's, then placed and warped)."""
    mask = np.ones(spec.dim)
    mask[[i for i, n in enumerate(spec.names) if n in ("root.vel_x", "root.vel_z", "root.yaw_rate")]] = 0.0
    return mask


def model_frame(spec: FeatureSpec, time: float) -> int:
    """The model's frame nearest ``time`` (seconds)."""
    return max(int(round(time * spec.fps)), 0)


def search_keys_of(spec: FeatureSpec, keys: list[PoseKey], frames: int | None = None) -> list[Key]:
    """Timed search keys at the model's frames ``round(time * fps)`` of the whole motion (at most
    ``frames - 1`` where given)."""
    out = []
    for k in keys:
        lrot, lpos = local_pose(spec, k)
        x, _ = encode(spec, np.stack([lrot, lrot]), np.stack([lpos, lpos]))  # two equal frames: zero velocity
        frame = model_frame(spec, k.time) if frames is None else min(model_frame(spec, k.time), frames - 1)
        out.append(Key(pose=x[0], mask=pose_mask(spec), frame=frame, label=k.label, local_rot=lrot, local_pos=lpos))
    return out


def check_times(spec: FeatureSpec, keys: list[PoseKey], frames: int, max_segments: int = MAX_SEGMENTS,
                out_fps: float | None = None) -> None:
    """Keys in increasing time order from 0, spread over at most ``max_segments`` clips of ``frames``,
    and (given ``out_fps``) on output frames of their own: two keys on one frame cannot both be met."""
    times = [k.time for k in keys]
    if any(b <= a for a, b in zip(times, times[1:])):
        raise InputError(f"key times must increase: {times}")
    if times[0] < 0:
        raise InputError(f"key times start at 0 (the first key), not {times[0]:.3f} s")
    at = [round(t * out_fps) for t in times] if out_fps else []
    same = next((i for i in range(1, len(at)) if at[i] == at[i - 1]), None)
    if same is not None:
        a, b = keys[same - 1], keys[same]
        raise InputError(f"{a.label} ({a.time:.3f} s) and {b.label} ({b.time:.3f} s) land on the same output frame "
                         f"{at[same]} at out_fps {out_fps:g}: key them at least {1 / out_fps:.3f} s apart or "
                         "raise out_fps")
    n = len(segment_starts(frames, model_frame(spec, times[-1])))
    if n > max_segments:
        longest = ((max_segments - 1) * (frames - OVERLAP) + frames - 1) / spec.fps
        raise InputError(f"keys span {times[-1]:.2f} s: that needs {n} segments of one {(frames - 1) / spec.fps:.1f} s "
                         f"clip, over the limit of {max_segments} (at most {longest:.1f} s); key a shorter range "
                         "or split it")


# ---- spans longer than one clip -----------------------------------------------------------------


def segment_starts(T: int, last: int, overlap: int = OVERLAP) -> list[int]:
    """Model frames where each segment's T-frame clip starts, 0, T - overlap, 2 (T - overlap), ...,
    until frame ``last`` is covered (the layout of :func:`dcmm.timeline.crossfade_concat`)."""
    step = T - overlap
    n = 1 + max(0, math.ceil((last - (T - 1)) / step))
    return [i * step for i in range(n)]


def search_budget(cfg: SearchConfig, T: int, keys: list[Key]) -> int:
    """The most iterations :func:`search_segments` reports for ``keys``: one search per segment."""
    return cfg.budget * len(segment_starts(T, max(k.frame for k in keys)))


def search_segments(G, spec: FeatureSpec, keys: list[Key], cfg: SearchConfig | None = None, callback=None,
                    overlap: int = OVERLAP) -> SearchResult:
    """:func:`dcmm.search.search_keys` for timed keys anywhere in a motion longer than one clip.

    Keys within one clip are one search (its result as it is). Otherwise segment i (seed
    ``cfg.seed + i``) searches its own keys, at its clip's frames, together with continuity keys
    pinning its first ``overlap`` frames to the motion's last ones, and is crossfaded on. A key goes to
    the first segment whose clip holds its frame, so in a later segment it lies past the continuity
    frames. ``callback(iteration, best)`` counts iterations over all segments; when it stops one
    search (cancel, time limit) the remaining ones stop at their first iteration. The result has no
    latent (``z`` None): the motion is several; its error is the worst segment's."""
    cfg = SearchConfig() if cfg is None else cfg
    T = G.cfg.frames
    starts = segment_starts(T, max(k.frame for k in keys), overlap)
    if len(starts) == 1:
        return search_keys(G, spec, keys, cfg, callback=callback)
    owner = [next(i for i, s in enumerate(starts) if k.frame <= s + T - 1) for k in keys]
    out, results, done = None, [], 0
    for i, start in enumerate(starts):
        cont = [] if out is None else continuity_keys(out[-overlap:])
        own = [replace(k, frame=k.frame - start) for k, o in zip(keys, owner) if o == i]
        step = None if callback is None else (lambda it, best, it0=done: callback(it0 + it, best))
        r = search_keys(G, spec, cont + own, replace(cfg, seed=cfg.seed + i), callback=step)
        out = r.clip if out is None else crossfade_concat([out, r.clip], overlap)
        results.append((start, len(cont), r))
        done += r.iterations
    return SearchResult(
        z=None, clip=out, error=max(r.error for _, _, r in results),
        key_frames=[s + f for s, c, r in results for f in r.key_frames[c:]],
        key_errors_deg=[e for _, c, r in results for e in r.key_errors_deg[c:]],
        key_errors_cm=[e for _, c, r in results for e in r.key_errors_cm[c:]],
        iterations=done, evaluations=sum(r.evaluations for _, _, r in results),
        seconds=sum(r.seconds for _, _, r in results))


def _place(spec: FeatureSpec, lrot, lpos, frame: int, yaw_to: float, xz_to: np.ndarray) -> None:
    """Rotate about the vertical and shift the whole clip (in place) so that at ``frame`` the root
    has heading ``yaw_to`` and ground position ``xz_to``."""
    yaw, tilt, gpos = root_state(spec, lrot, lpos)
    turn = yaw_to - yaw[frame]
    R = Rotation.from_euler("Y", turn).as_quat()
    gpos = quat_apply(np.broadcast_to(R, gpos.shape[:-1] + (4,)), gpos)
    gpos[:, [0, 2]] += xz_to - gpos[frame, [0, 2]]
    _set_root(spec, lrot, lpos, yaw + turn, tilt, gpos)


def _warp_heading(spec: FeatureSpec, lrot, lpos, frames: list[int], yaws: list[float], fade: float) -> None:
    """Warp the root heading (in place) through ``yaws`` at ``frames`` (the C2 offset curve)."""
    if not frames:
        return
    yaw, tilt, gpos = root_state(spec, lrot, lpos)
    delta = np.angle(np.exp(1j * np.array([y - yaw[f] for f, y in zip(frames, yaws)])))  # wrapped to +-pi
    delta = np.unwrap(delta)[:, None]  # each offset the turn nearest the previous one: no 340 degree sweep
    d = offset_curve(len(yaw), frames, delta, fade)[:, 0]
    _set_root(spec, lrot, lpos, yaw + d, tilt, gpos)


def _warp_ground(spec: FeatureSpec, lrot, lpos, frames: list[int], xz: list[np.ndarray]) -> None:
    """Move the root on the ground (in place) through ``xz`` at ``frames``: the C2 offset curve, held
    (not faded) before the first and after the last key, so the path beyond the keys is the clip's
    own path moved along; a fading offset of metres would drag the root back over one second."""
    if not frames:
        return
    yaw, tilt, gpos = root_state(spec, lrot, lpos)
    offsets = np.stack([t - gpos[f, [0, 2]] for f, t in zip(frames, xz)])  # (M, 2)
    gpos[:, [0, 2]] += offset_curve(len(yaw), frames, offsets, fade=np.inf)
    _set_root(spec, lrot, lpos, yaw, tilt, gpos)


def exact_pose_keys(spec: FeatureSpec, x: np.ndarray, keys: list[PoseKey], out_fps: float, cleanup: bool = False,
                    cfg: WarpConfig | None = None, root_keys: list[bool] | None = None,
                    ) -> tuple[np.ndarray, np.ndarray, list[int], WarpReport]:
    """Decode a found clip (T, D) at ``out_fps``, place it at the first key and warp it through every
    key exactly: (lrot (F, J, 4), lpos (F, J, 3), the keys' output frames, the warp report).
    ``root_keys[i]`` False: key i pins the pose, the root's height and tilt, but not where the root
    stands on the ground nor its heading (those stay the clip's; the first key always places it)."""
    cfg = WarpConfig() if cfg is None else cfg
    from dcmm.generate import clip_to_local

    lrot, lpos, out_fps = clip_to_local(spec, x, out_fps, cleanup=cleanup)
    F = lrot.shape[0]
    root_keys = [True] * len(keys) if root_keys is None else [True] + list(root_keys[1:])
    frames = [int(min(round(k.time * out_fps), F - 1)) for k in keys]
    poses = [local_pose(spec, k) for k in keys]
    states = [root_state(spec, r[None], p[None]) for r, p in poses]  # (yaw, tilt, gpos) of each key
    _place(spec, lrot, lpos, frames[0], float(states[0][0][0]), states[0][2][0, [0, 2]])
    held = [i for i, r in enumerate(root_keys) if r]
    _warp_heading(spec, lrot, lpos, [frames[i] for i in held], [float(states[i][0][0]) for i in held],
                  cfg.fade * out_fps)
    _warp_ground(spec, lrot, lpos, [frames[i] for i in held], [states[i][2][0, [0, 2]] for i in held])
    search = search_keys_of(spec, keys, int(np.ceil(F * spec.fps / out_fps)) + 1)
    pins = pins_from_keys(spec, search, [0] * len(keys), out_fps, F)  # targets; frames set below
    for pin, f, s, k, r in zip(pins, frames, states, search, root_keys):
        pin.frame, pin.root_xz = f, (s[2][0, [0, 2]] if r else None)  # met already: the report checks it
        pin.rot.update({j: k.local_rot[j] for j in _unmodelled(spec, k)})
    lrot, lpos, report = warp_to_pins(spec, lrot, lpos, out_fps, pins, cfg)
    return lrot, lpos, frames, report


def _unmodelled(spec: FeatureSpec, key: Key) -> list[int]:
    """Non-root joints below the root that the model keeps no channels of (their rotations are the
    data's constant): pinned too, so that every joint of the key holds."""
    pinned, _ = key_joints(spec, Key(pose=key.pose))
    anc = spec.skeleton.parents
    below = [j for j in range(spec.skeleton.num_joints) if _below(anc, j, spec.root)]
    return [j for j in below if j not in pinned and j != spec.root]


def _below(parents, j: int, root: int) -> bool:
    while j >= 0:
        if j == root:
            return True
        j = parents[j]
    return False
