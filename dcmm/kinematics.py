"""Rotations and forward kinematics.

Notation (declared once for the whole project):
- ``lrot`` / ``lpos``: joint-local rotations (quaternions) and translations, ``[..., J, 4]`` / ``[..., J, 3]``;
- ``grot`` / ``gpos``: global (world) rotations and positions of the same shapes;
- quaternions are scipy's scalar-last ``(x, y, z, w)``;
- Euler orders are uppercase = intrinsic, as BVH means them: channels "Zrotation Xrotation
  Yrotation" -> ``"ZXY"`` (scipy ``Rotation.from_euler("ZXY", [z, x, y])``) -> R = Rz @ Rx @ Ry;
  radians inside, degrees only at the BVH boundary (:mod:`dcmm.io.bvh`, ``Motion.values``).
- world axes: Y up (BVH convention), units of the file (centimetres in the shared data).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dcmm.io.bvh import Motion, Skeleton


def motion_to_local(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """(F, J, 4) local quaternions and (F, J, 3) local translations of a BVH motion.

    A joint's translation is its position channels where it has them (as BVH readers such as
    three.js and Blender treat them), otherwise its OFFSET.
    """
    sk = motion.skeleton
    F, J = motion.num_frames, sk.num_joints
    lrot = np.zeros((F, J, 4))
    lrot[..., 3] = 1.0
    lpos = np.broadcast_to(sk.offsets, (F, J, 3)).copy()
    off = sk.channel_offsets()
    by_order: dict[str, list[tuple[int, list[int]]]] = {}  # one scipy call per Euler order
    for j, chans in enumerate(sk.channels):
        cols = {c: off[j] + k for k, c in enumerate(chans)}
        order = sk.rotation_order(j)
        if order:
            by_order.setdefault(order, []).append((j, [cols[f"{a}rotation"] for a in order]))
        for axis, a in enumerate("XYZ"):
            if f"{a}position" in cols:
                lpos[:, j, axis] = motion.values[:, cols[f"{a}position"]]
    for order, items in by_order.items():
        if not F:
            continue
        js = [j for j, _ in items]
        angles = motion.values[:, [c for _, cs in items for c in cs]].reshape(F * len(js), len(order))
        lrot[:, js] = Rotation.from_euler(order, angles, degrees=True).as_quat().reshape(F, len(js), 4)
    return lrot, lpos


def local_to_values(skeleton: Skeleton, lrot: np.ndarray, lpos: np.ndarray) -> np.ndarray:
    """Inverse of :func:`motion_to_local`: (F, C) channel values in file order and degrees."""
    F = lrot.shape[0]
    off = skeleton.channel_offsets()
    values = np.zeros((F, skeleton.num_channels))
    for j, chans in enumerate(skeleton.channels):
        order = skeleton.rotation_order(j)
        angles = np.zeros((F, 3))  # no frames: nothing to convert
        if order and F:  # a hinge's order is completed with its missing axes, whose angles the file cannot hold
            angles = Rotation.from_quat(lrot[:, j]).as_euler(skeleton.euler_order(j), degrees=True)
            if len(order) == 2:  # the other solution (a + 180, 180 - b, c + 180) where the dropped angle is c ~ 180
                flip = np.abs(angles[:, 2]) > 90.0
                angles[flip] = (angles[flip] + [180.0, 0.0, 180.0]) * [1, -1, 1] + [0.0, 180.0, 0.0]
                angles = (angles + 180.0) % 360.0 - 180.0
            angles = np.degrees(np.unwrap(np.radians(angles), axis=0))  # no +-180 jumps in files
        for k, c in enumerate(chans):
            if c.endswith("rotation"):
                values[:, off[j] + k] = angles[:, order.index(c[0])]
            else:
                values[:, off[j] + k] = lpos[:, j, "XYZ".index(c[0])]
    return values


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of scalar-last quaternions, broadcasting over leading axes."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]  # views (np.moveaxis costs more than the product)
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def quat_inv(q: np.ndarray) -> np.ndarray:
    """Inverse (conjugate) of unit scalar-last quaternions ``[..., 4]``."""
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_apply(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v [..., 3]`` by quaternions ``q [..., 4]``."""
    xyz, w = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)


def forward_kinematics(parents: np.ndarray, lrot: np.ndarray, lpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations and positions ``[..., J, 4]``, ``[..., J, 3]`` from local ones.

    grot_j = grot_parent * lrot_j ;  gpos_j = gpos_parent + grot_parent (lpos_j)
    """
    grot = np.empty_like(lrot)
    gpos = np.empty_like(lpos)
    for j, p in enumerate(parents):
        if p < 0:
            grot[..., j, :], gpos[..., j, :] = lrot[..., j, :], lpos[..., j, :]
        else:
            grot[..., j, :] = quat_mul(grot[..., p, :], lrot[..., j, :])
            gpos[..., j, :] = gpos[..., p, :] + quat_apply(grot[..., p, :], lpos[..., j, :])
    return grot, gpos


def end_site_positions(skeleton: Skeleton, grot: np.ndarray, gpos: np.ndarray) -> dict[int, np.ndarray]:
    """World positions ``[..., 3]`` of each End Site, keyed by the joint that carries it."""
    return {j: gpos[..., j, :] + quat_apply(grot[..., j, :], e)
            for j, e in enumerate(skeleton.end_sites) if e is not None}


def resample_local(lrot: np.ndarray, lpos: np.ndarray, src_fps: float, dst_fps: float,
                   phase: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Resample local poses from ``src_fps`` to ``dst_fps``.

    An integer ratio takes every k-th frame starting at ``phase`` (exact, no interpolation);
    any other ratio interpolates: slerp for rotations, linear for translations.
    """
    F = lrot.shape[0]
    k = integer_ratio(src_fps, dst_fps)
    if k:
        return lrot[phase::k], lpos[phase::k]
    if F < 2:
        return lrot.copy(), lpos.copy()
    t_src = np.arange(F) / src_fps
    # The 1e-9 slack keeps a last sample that lands on the last source frame up to rounding;
    # clamp it so that it is never past the end (Slerp refuses extrapolation, e.g. 25 -> 10 fps).
    t_dst = np.minimum(np.arange(0.0, t_src[-1] + 1e-9, 1.0 / dst_fps), t_src[-1])
    out_rot = np.empty((len(t_dst),) + lrot.shape[1:])
    for j in range(lrot.shape[1]):
        out_rot[:, j] = Slerp(t_src, Rotation.from_quat(lrot[:, j]))(t_dst).as_quat()
    flat = lpos.reshape(F, -1)
    out_pos = np.stack([np.interp(t_dst, t_src, flat[:, c]) for c in range(flat.shape[1])], axis=1)
    return out_rot, out_pos.reshape((len(t_dst),) + lpos.shape[1:])


def motion_from_local(skeleton: Skeleton, lrot: np.ndarray, lpos: np.ndarray, fps: float,
                      source: str = "<generated>") -> Motion:
    """A BVH motion of ``skeleton`` at ``fps`` from (F, J, 4) / (F, J, 3) local poses."""
    return Motion(skeleton=skeleton, frame_time=1.0 / fps, values=local_to_values(skeleton, lrot, lpos), source=source)


def resample_motion(motion: Motion, fps: float, source: str | None = None) -> Motion:
    """``motion`` resampled to ``fps`` (:func:`resample_local`: every k-th frame or slerp)."""
    lrot, lpos = resample_local(*motion_to_local(motion), motion.fps, fps)
    return motion_from_local(motion.skeleton, lrot, lpos, fps, motion.source if source is None else source)


def integer_ratio(src_fps: float, dst_fps: float) -> int | None:
    """k if ``src_fps`` is k times ``dst_fps`` (BVH frame times are printed with few digits), else None."""
    ratio = src_fps / dst_fps
    k = int(round(ratio))
    return k if k >= 1 and abs(ratio - k) < 1e-3 * k else None


def rotation_angle_deg(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Angle in degrees of the rotation between quaternions ``qa`` and ``qb`` (any shapes)."""
    dot = np.abs(np.sum(qa * qb, axis=-1)) / (np.linalg.norm(qa, axis=-1) * np.linalg.norm(qb, axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(dot, -1.0, 1.0)))
