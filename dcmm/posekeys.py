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

Rotations: quaternions scalar-last (x, y, z, w), or Euler degrees in each joint's BVH channel order
(intrinsic, as :mod:`dcmm.kinematics` declares). Joints above the model's root (a BVH's fixed
top joint) sit at the model's fixed parent frame; their rotations in a key are not used.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dcmm.errors import InputError
from dcmm.features import FeatureSpec, encode
from dcmm.kinematics import quat_apply, quat_inv
from dcmm.search import Key
from dcmm.search.warp import WarpConfig, WarpReport, _set_root, key_joints, offset_curve, pins_from_keys, root_state, \
    warp_to_pins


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
            if v.shape != (4,) or not np.isfinite(v).all() or np.linalg.norm(v) < 1e-6:
                raise InputError(f"{what}: rotation of {name!r} must be a non-zero quaternion [x, y, z, w]")
            q[j] = v / np.linalg.norm(v)
        else:
            order = sk.rotation_order(j) or "ZXY"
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


def search_keys_of(spec: FeatureSpec, keys: list[PoseKey], frames: int) -> list[Key]:
    """Timed search keys at the model's frames ``round(time * fps)`` (clip of ``frames`` frames)."""
    out = []
    for k in keys:
        lrot, lpos = local_pose(spec, k)
        x, _ = encode(spec, np.stack([lrot, lrot]), np.stack([lpos, lpos]))  # two equal frames: zero velocity
        frame = int(min(max(round(k.time * spec.fps), 0), frames - 1))
        out.append(Key(pose=x[0], mask=pose_mask(spec), frame=frame, label=k.label, local_rot=lrot, local_pos=lpos))
    return out


def check_times(spec: FeatureSpec, keys: list[PoseKey], frames: int) -> None:
    """Keys must lie within one generated clip, in increasing time order."""
    span = (frames - 1) / spec.fps
    times = [k.time for k in keys]
    if any(b <= a for a, b in zip(times, times[1:])):
        raise InputError(f"key times must increase: {times}")
    if times[0] < 0 or times[-1] > span + 1e-9:
        raise InputError(f"keys span {times[0]:.3f}..{times[-1]:.3f} s, but one generated clip lasts {span:.2f} s "
                         f"(0..{span:.2f}); spans longer than one clip (composed from segments) are not yet "
                         "supported: key a shorter range")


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
    yaw, tilt, gpos = root_state(spec, lrot, lpos)
    delta = np.array([[np.angle(np.exp(1j * (y - yaw[f])))] for f, y in zip(frames, yaws)])  # wrapped to +-pi
    d = offset_curve(len(yaw), frames, delta, fade)[:, 0]
    _set_root(spec, lrot, lpos, yaw + d, tilt, gpos)


def exact_pose_keys(spec: FeatureSpec, x: np.ndarray, keys: list[PoseKey], out_fps: float, cleanup: bool = False,
                    cfg: WarpConfig = WarpConfig()) -> tuple[np.ndarray, np.ndarray, list[int], WarpReport]:
    """Decode a found clip (T, D) at ``out_fps``, place it at the first key and warp it through every
    key exactly: (lrot (F, J, 4), lpos (F, J, 3), the keys' output frames, the warp report)."""
    from dcmm.generate import clip_to_local

    lrot, lpos, out_fps = clip_to_local(spec, x, out_fps, cleanup=cleanup)
    F = lrot.shape[0]
    frames = [int(min(round(k.time * out_fps), F - 1)) for k in keys]
    poses = [local_pose(spec, k) for k in keys]
    states = [root_state(spec, r[None], p[None]) for r, p in poses]  # (yaw, tilt, gpos) of each key
    _place(spec, lrot, lpos, frames[0], float(states[0][0][0]), states[0][2][0, [0, 2]])
    _warp_heading(spec, lrot, lpos, frames, [float(s[0][0]) for s in states], cfg.fade * out_fps)
    search = search_keys_of(spec, keys, int(np.ceil(F * spec.fps / out_fps)) + 1)
    pins = pins_from_keys(spec, search, [0] * len(keys), out_fps, F)  # targets; frames set below
    for pin, f, s, k in zip(pins, frames, states, search):
        pin.frame, pin.root_xz = f, s[2][0, [0, 2]]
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
