"""World-space geometry of a normalised clip: decode its features (:func:`dcmm.features.decode_normalised`) and
run forward kinematics. The measures of :mod:`dcmm.evaluate` and the benchmarks read joints here."""
from __future__ import annotations

import numpy as np

from dcmm.features import FeatureSpec, decode_normalised
from dcmm.kinematics import forward_kinematics


def clip_globals(spec: FeatureSpec, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, J, 4) global quaternions and (T, J, 3) world positions of a normalised clip (T, D)."""
    lrot, lpos = decode_normalised(spec, x)
    return forward_kinematics(spec.skeleton.parents, lrot, lpos)


def clip_positions(spec: FeatureSpec, x: np.ndarray) -> np.ndarray:
    """(T, J, 3) world joint positions of a normalised clip (T, D)."""
    return clip_globals(spec, x)[1]
