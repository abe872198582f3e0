"""Seam figures: the frame-to-frame root and joint changes of a motion, real motion's percentiles of
them, and the largest change near the seams of a joined motion (:mod:`dcmm.transition`'s, a timeline's).
benchmarks/transitions.py tests a seam as within real motion's 99th percentile of each change.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dcmm.features import FeatureSpec


@dataclass
class FrameChange:
    """Frame-to-frame change of a motion, per step t -> t + 1 (arrays of T - 1)."""

    root_cm: np.ndarray  # root (world) displacement, cm
    root_deg: np.ndarray  # root (world) rotation, degrees
    joint_cm: np.ndarray  # largest world displacement of any joint, cm
    joint_deg: np.ndarray  # largest local rotation of any non-root joint, degrees

    FIELDS = ("root_cm", "root_deg", "joint_cm", "joint_deg")


def frame_changes(spec: FeatureSpec, x: np.ndarray) -> FrameChange:
    """Frame-to-frame root and joint changes of a normalised motion (T, D)."""
    from dcmm.features import decode_normalised
    from dcmm.kinematics import forward_kinematics, rotation_angle_deg

    lrot, lpos = decode_normalised(spec, x)
    grot, gpos = forward_kinematics(spec.skeleton.parents, lrot, lpos)  # (T, J, 4), (T, J, 3)
    r = spec.root
    others = [j for j in range(spec.skeleton.num_joints) if j != r]
    return FrameChange(root_cm=np.linalg.norm(np.diff(gpos[:, r], axis=0), axis=-1),
                       root_deg=rotation_angle_deg(grot[1:, r], grot[:-1, r]),
                       joint_cm=np.linalg.norm(np.diff(gpos, axis=0), axis=-1).max(-1),
                       joint_deg=rotation_angle_deg(lrot[1:, others], lrot[:-1, others]).max(-1))


def real_change_percentile(spec: FeatureSpec, windows: np.ndarray, q: float = 99.0) -> dict[str, float]:
    """The q-th percentile of each frame-to-frame change over real windows (W, T, D)."""
    ch = [frame_changes(spec, w) for w in windows]
    return {f: float(np.percentile(np.concatenate([getattr(c, f) for c in ch]), q)) for f in FrameChange.FIELDS}


def seam_changes(spec: FeatureSpec, x: np.ndarray, seams: list[int], radius: int = 2) -> dict[str, float]:
    """The largest frame-to-frame change in steps within ``radius`` frames of each seam (a seam at
    frame s is the step s - 1 -> s)."""
    ch = frame_changes(spec, x)
    steps = sorted({t for s in seams for t in range(s - radius, s + radius) if 0 <= t < len(x) - 1})
    if not steps:
        return {f: float("nan") for f in FrameChange.FIELDS}
    return {f: float(getattr(ch, f)[steps].max()) for f in FrameChange.FIELDS}
