"""Interpolated clips finished as transitions are (paper 4.3: the clip of a latent between two).

The clip G(z(s)) of an interpolated latent (:func:`dcmm.paths.interpolate`) is a generated clip
like any other, and benchmarks/transitions.py measured it as jerky as the generator's clips: more
than real motion, and its feet slide in about half of its frames. So, by default, it is finished
with the searched transition's steps (:mod:`dcmm.transition`, steps 1, 2 and 4), none of them
copied here:

1. *edges*: its first and last ``edge`` frames (the generator's jerkiest, 2-3x its other frames)
   are replaced by constant-velocity extrapolation of the frames next to them
   (:func:`dcmm.transition.repair_edges`);
2. *low-pass*: a Gaussian of ``smooth`` frames (:func:`dcmm.transition.low_pass`);
3. *planted feet*: every contact pinned with leg IK (:func:`dcmm.cleanup.clean_foot_contacts_within`
   over the whole clip; only the legs' channels change: :func:`dcmm.transition.legs_onto`).

The latent stays slerp(z0, z1, s): it is where the clip came from, not a code of the finished clip.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dcmm.errors import InputError
from dcmm.features import FeatureSpec
from dcmm.models import Decoder
from dcmm.transition import TransitionConfig, legs_onto, low_pass, repair_edges


@dataclass
class FinishConfig:
    """How a generated clip is finished; the defaults are the transition's (benchmarks/transitions.py
    measures both, raw and finished, at t = 0.25 / 0.5 / 0.75)."""

    edge: int = TransitionConfig.edge  # frames at each end replaced by extrapolation (0 = play them as generated;
    #                                    measured at t = 0.5 on 50 latent pairs: edges take jerk 2,247 -> 1,891 and
    #                                    foot sliding 0.175 -> 0.147, and cost realism, nearest real window 5.31 -> 6.56)
    smooth: float = TransitionConfig.smooth  # std (frames) of the Gaussian low-pass (0 = none)
    pin_feet: bool = TransitionConfig.pin_feet  # pin planted feet (leg IK); off: they slide as the generator's do


RAW = FinishConfig(edge=0, smooth=0.0, pin_feet=False)  # the clip as generated


def pin_clip_feet(spec: FeatureSpec, x: np.ndarray) -> np.ndarray:
    """Normalised clip ``x`` (T, D) with every planted foot pinned (leg IK); only the legs' channels
    of the frames IK changes move (a skeleton without legs: a copy)."""
    from dcmm.cleanup import clean_foot_contacts_within
    from dcmm.features import decode_normalised

    lrot, lpos = decode_normalised(spec, x)
    new, _ = clean_foot_contacts_within(spec.skeleton, lrot, lpos, spec.fps, 0, len(x))
    return legs_onto(spec, x, new, lrot, lpos)


def finish_clip(spec: FeatureSpec, x: np.ndarray, cfg: FinishConfig | None = None) -> np.ndarray:
    """Generated clip ``x`` (T, D), normalised, with the steps of the module docstring (a new array)."""
    cfg = FinishConfig() if cfg is None else cfg
    if cfg.edge < 0 or cfg.smooth < 0:
        raise ValueError(f"edge and smooth must be >= 0 frames, not {cfg.edge} and {cfg.smooth}")
    if cfg.edge and len(x) - 2 * cfg.edge < 2:  # repair_edges needs two frames to extrapolate from
        raise InputError(f"--edge {cfg.edge} leaves fewer than 2 of the clip's {len(x)} frames; at most "
                         f"{(len(x) - 2) // 2}")
    x = np.asarray(x, np.float64)
    x = low_pass(repair_edges(x, 0, len(x), cfg.edge), cfg.smooth)  # steps 1 and 2
    return pin_clip_feet(spec, x) if cfg.pin_feet else x  # step 3


def interpolate(G: Decoder, spec: FeatureSpec, z0: np.ndarray, z1: np.ndarray, s: float,
                d0: np.ndarray | None = None, d1: np.ndarray | None = None,
                cfg: FinishConfig | None = None) -> np.ndarray:
    """The clip G(z(s)) of :func:`dcmm.paths.interpolate` (T, D), finished (:func:`finish_clip`)."""
    from dcmm.paths import interpolate as generated

    return finish_clip(spec, generated(G, z0, z1, s, d0, d1), cfg)
