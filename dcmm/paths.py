"""Latent paths (paper 4.3): spherical interpolation of latents, the clip between two latents and
the paper's transition.

    z(s) = sin((1 - s) theta) / sin(theta) z0 + sin(s theta) / sin(theta) z1,   cos(theta) = z0.z1 / |z0||z1|

A transition from z0 to z1 plays frame t of G(z(s_t)), s_t = t / (T - 1) (frames counted from 0), so
that it starts on z0's first frame and ends on z1's last. Detail codes (a detail-refined key-pose
search's results) are interpolated linearly alongside. The searched transition that meets both clips
at chosen frames is :mod:`dcmm.transition`.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from dcmm.models import Decoder


def slerp(z0: np.ndarray, z1: np.ndarray, s: float | np.ndarray) -> np.ndarray:
    """Slerp (paper section 4.3), z(s) = sin((1 - s) theta) / sin(theta) z0 + sin(s theta) / sin(theta) z1
    with theta the angle between z0 and z1; ``s`` scalar or (S,) -> (N,) or (S, N).

    theta ~ 0 (parallel latents): sin(theta) -> 0, the formula tends to linear interpolation,
    which we use below theta = 1e-6. theta ~ pi (opposite latents): every great circle joins
    them, so the path is undefined; we keep the formula (it stays finite down to theta = pi - 1e-6)
    and below that bend the path through a fixed direction orthogonal to z0.
    """
    z0, z1 = np.asarray(z0, float), np.asarray(z1, float)
    s_arr = np.atleast_1d(np.asarray(s, float))[:, None]  # (S, 1)
    cos = np.dot(z0, z1) / (np.linalg.norm(z0) * np.linalg.norm(z1))
    theta = math.acos(float(np.clip(cos, -1.0, 1.0)))
    if theta < 1e-6:
        out = (1 - s_arr) * z0 + s_arr * z1
    elif math.pi - theta < 1e-6:
        mid = _orthogonal(z0) * math.sqrt(np.linalg.norm(z0) * np.linalg.norm(z1))
        first = s_arr < 0.5
        out = np.where(first, slerp(z0, mid, np.clip(2 * s_arr[:, 0], 0, 1)), slerp(mid, z1, np.clip(2 * s_arr[:, 0] - 1, 0, 1)))
    else:
        out = (np.sin((1 - s_arr) * theta) * z0 + np.sin(s_arr * theta) * z1) / math.sin(theta)
    return out[0] if np.ndim(s) == 0 else out


def _orthogonal(z: np.ndarray) -> np.ndarray:
    e = np.zeros_like(z)
    e[int(np.argmin(np.abs(z)))] = 1.0
    v = e - np.dot(e, z) / np.dot(z, z) * z
    return v / np.linalg.norm(v)


@torch.no_grad()
def decode_latents(G: Decoder, z: np.ndarray, detail: np.ndarray | None = None) -> np.ndarray:
    """Clips G(z, detail) for latents (N,) or (B, N) and detail codes (C, T) (one for all),
    (B, C, T) or None: (B, T, D)."""
    zt = torch.tensor(np.atleast_2d(z), dtype=torch.float32)
    if detail is None:
        return G(zt).numpy()
    return G(zt, detail=torch.tensor(np.asarray(detail), dtype=torch.float32)).numpy()


def lerp_details(G: Decoder, d0: np.ndarray | None, d1: np.ndarray | None, s) -> np.ndarray | None:
    """Detail codes along an interpolation: (1 - s) d0 + s d1 for scalar or (S,) ``s``, a missing
    code counting as zero; None when neither end has one (the clips are then plain G(z))."""
    if d0 is None and d1 is None:
        return None
    zero = np.zeros(G.detail_shape)
    d0, d1 = (zero if d0 is None else np.asarray(d0)), (zero if d1 is None else np.asarray(d1))
    s_arr = np.asarray(s, float)[..., None, None]
    return (1 - s_arr) * d0 + s_arr * d1


def interpolate(G: Decoder, z0: np.ndarray, z1: np.ndarray, s: float,
                d0: np.ndarray | None = None, d1: np.ndarray | None = None) -> np.ndarray:
    """Whole clip G(z(s)) for one 0 <= s <= 1 (paper: 0 < t_c < T). Detail codes of the ends, if
    any (results of a detail-refined key-pose search), are interpolated linearly alongside."""
    return decode_latents(G, slerp(z0, z1, s), lerp_details(G, d0, d1, s))[0]


def transition(G: Decoder, z0: np.ndarray, z1: np.ndarray,
               d0: np.ndarray | None = None, d1: np.ndarray | None = None) -> np.ndarray:
    """Transition clip (T, D): frame t is frame t of G(z(s_t)), s_t = (t - 1) / (T - 1) (detail
    codes, if any, interpolated linearly with the same s_t)."""
    T = G.frames
    s = np.linspace(0.0, 1.0, T)
    clips = decode_latents(G, slerp(z0, z1, s), lerp_details(G, d0, d1, s))  # (T, T, D): clip of every z(s_t)
    return clips[np.arange(T), np.arange(T)]  # frame t of clip t
