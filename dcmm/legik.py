"""Analytic two-bone leg IK (hip -> knee -> ankle) for the foot-contact clean-up of :mod:`dcmm.cleanup`.

The knee stays in its current bending plane (law of cosines for the hip angle), the foot keeps its
world rotation, and only the upper leg, lower leg and foot rotations change. Shapes follow
:mod:`dcmm.kinematics`: ``lrot`` / ``lpos`` are ``(T, J, 4)`` / ``(T, J, 3)`` local poses,
quaternions scalar-last ``(x, y, z, w)``, world Y up, file units (centimetres in the data).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dcmm.kinematics import forward_kinematics, quat_apply, quat_inv, quat_mul

EPS = 1e-9  # lengths (cm) below this count as zero


@dataclass
class LegChain:
    """Joint indices of one leg; ``toe`` is a toe joint, or -1 when the foot has none."""

    hip: int  # upper leg joint (its translation is the hip position)
    knee: int  # lower leg joint
    ankle: int  # foot joint
    toe: int  # toe joint (child of the ankle named "toe"), -1 if none


# --------------------------------------------------------------------------------------------
# Quaternion helpers


def _unit(v: np.ndarray) -> np.ndarray:
    """``v [..., 3]`` scaled to unit length (zero vectors stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, EPS)


def _axis_angle_quat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions ``[..., 4]`` rotating by ``angle [...]`` about unit ``axis [..., 3]``."""
    half = 0.5 * angle[..., None]
    return np.concatenate([axis * np.sin(half), np.cos(half)], axis=-1)


def _frames_rotation(e1: np.ndarray, n1: np.ndarray, e2: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Quaternions ``[..., 4]`` of the rotation taking orthonormal pair (e1, n1) onto (e2, n2)."""
    f1 = np.stack([e1, n1, np.cross(e1, n1)], axis=-1)  # [..., 3, 3], columns
    f2 = np.stack([e2, n2, np.cross(e2, n2)], axis=-1)
    m = f2 @ np.swapaxes(f1, -1, -2)
    return Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat().reshape(e1.shape[:-1] + (4,))

def children(parents: np.ndarray, j: int) -> list[int]:
    """Indices of the joints whose parent is ``j``."""
    return [int(c) for c in np.flatnonzero(np.asarray(parents) == j)]


# --------------------------------------------------------------------------------------------
# Two-bone IK


def _perpendicular(v: np.ndarray, u: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Unit part of ``v [..., 3]`` perpendicular to unit ``u``; ``fallback`` where that part is ~0."""
    p = v - np.sum(v * u, axis=-1, keepdims=True) * u
    scale = np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1.0)
    small = np.linalg.norm(p, axis=-1, keepdims=True) < 1e-6 * scale  # v (nearly) along u
    if np.any(small):
        fb = fallback - np.sum(fallback * u, axis=-1, keepdims=True) * u
        any_axis = np.where(np.abs(u[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
        fb = np.where(np.linalg.norm(fb, axis=-1, keepdims=True) < 1e-6, np.cross(u, any_axis), fb)
        p = np.where(small, fb, p)
    return _unit(p)


def knee_direction(a: np.ndarray, b: np.ndarray, c: np.ndarray, bend: np.ndarray) -> np.ndarray:
    """Unit direction ``[..., 3]`` from the hip-ankle line to the knee (``bend`` where it is straight)."""
    return _perpendicular(b - a, _unit(c - a), bend)


def two_bone_positions(a: np.ndarray, c: np.ndarray, pole: np.ndarray, target: np.ndarray,
                       l1: np.ndarray, l2: np.ndarray):
    """New knee, ankle ``[..., 3]`` and bending-plane normal for hip ``a``, ankle ``c``, ``target``.

    Law of cosines for the hip angle; the knee goes the way of ``pole`` (a unit direction, the
    current knee's, see :func:`knee_direction`) made perpendicular to the hip-target line.
    Out-of-reach targets give a straight leg pointing at them; too-close ones a fully folded leg.
    """
    to_t = target - a
    d = np.linalg.norm(to_t, axis=-1)  # [...]
    u = np.where(d[..., None] > EPS, to_t / np.maximum(d, EPS)[..., None], _unit(c - a))
    d = np.clip(d, np.abs(l1 - l2), l1 + l2)
    cos_a = np.clip((l1 ** 2 + d ** 2 - l2 ** 2) / np.maximum(2 * l1 * d, EPS), -1.0, 1.0)
    p = _perpendicular(pole, u, pole)
    knee = a + l1[..., None] * (cos_a[..., None] * u + np.sqrt(1 - cos_a ** 2)[..., None] * p)
    return knee, a + d[..., None] * u, _unit(np.cross(u, p))


def leg_world_rotations(a, b, c, knee, ankle, n_old, n_new, g_upper, g_lower):
    """New world rotations ``[..., 4]`` of the upper and lower leg that move (b, c) to (knee, ankle).

    The upper leg turns so that its bone and the bending-plane normal ``n_old`` land on the new
    ones (no spurious twist); the lower leg then turns about ``n_new`` only (the knee stays a hinge).
    """
    r1 = _frames_rotation(_unit(b - a), n_old, _unit(knee - a), n_new)
    shin = quat_apply(r1, c - b)  # lower leg after r1, in the new plane
    want = ankle - knee
    angle = np.arctan2(np.sum(n_new * np.cross(shin, want), axis=-1), np.sum(shin * want, axis=-1))
    r2 = _axis_angle_quat(n_new, angle)
    return quat_mul(r1, g_upper), quat_mul(r2, quat_mul(r1, g_lower))


def solve_leg_ik(parents: np.ndarray, lrot: np.ndarray, lpos: np.ndarray, chain: LegChain,
                 target: np.ndarray, bend: np.ndarray | None = None) -> np.ndarray:
    """Local rotations ``(T, J, 4)`` (a new array) that put the chain's ankle on ``target (T, 3)``.

    Only the upper leg, lower leg and foot rotations change; the foot keeps its world rotation.
    Bone lengths are the norms of the knee and ankle translations. ``bend (T, 3)``: knee direction
    for straight legs (default: the foot's forward, i.e. its toe or first child direction).
    """
    grot, gpos = forward_kinematics(parents, lrot, lpos)
    h, k, f = chain.hip, chain.knee, chain.ankle
    a, b, c = gpos[:, h], gpos[:, k], gpos[:, f]
    if bend is None:
        kids = children(parents, f)
        tip = gpos[:, kids[0]] if kids else c + quat_apply(grot[:, f], np.array([0.0, 0.0, 1.0]))
        bend = tip - c
    l1, l2 = np.linalg.norm(lpos[:, k], axis=-1), np.linalg.norm(lpos[:, f], axis=-1)  # (T,)
    pole = knee_direction(a, b, c, bend)
    knee, ankle, n_new = two_bone_positions(a, c, pole, target, l1, l2)
    n_old = _unit(np.cross(_unit(c - a), pole))
    g_up, g_lo = leg_world_rotations(a, b, c, knee, ankle, n_old, n_new, grot[:, h], grot[:, k])
    g_par = grot[:, parents[h]] if parents[h] >= 0 else np.broadcast_to([0.0, 0, 0, 1], g_up.shape)
    out = lrot.copy()
    out[:, h] = quat_mul(quat_inv(g_par), g_up)
    out[:, k] = quat_mul(quat_inv(g_up), g_lo)
    out[:, f] = quat_mul(quat_inv(g_lo), grot[:, f])
    return out
