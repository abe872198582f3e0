"""Transition quality: clips between two random latents (the default searched transition and the
paper's), against a linear crossfade of the same two clips and the source clips themselves."""
from __future__ import annotations

import numpy as np
import torch

from dcmm.evaluate.quality import foot_sliding_fraction, joint_motion_stats, nearest_distances
from dcmm.features import FeatureSpec
from dcmm.generate import generate, sample_latents
from dcmm.paths import transition
from dcmm.transition import DEFAULT_VIA, TransitionConfig, search_transition


def transition_section(G: torch.nn.Module, spec: FeatureSpec, n: int, seed: int, world: int = 200,
                       reference: np.ndarray | None = None) -> dict:
    """Transitions between two random latents: the default (a searched clip, seams inertialized:
    :mod:`dcmm.transition`) and the paper's (frame t of G(z(s_t))), against a linear crossfade of the
    same two clips over the same frames (feature space, weight s_t = (t - 1) / (T - 1)): foot sliding,
    peak joint acceleration, jerk and realism (distance to the nearest of the given real windows) over
    the transition, next to the source clips themselves."""
    z = sample_latents(2 * n, G.cfg.latent_dim, seed + 11).numpy()
    z0, z1 = z[:n], z[n:]
    a, b = generate(G, z0), generate(G, z1)
    T = a.shape[1]
    s = np.linspace(0.0, 1.0, T)[None, :, None]
    fade = (1.0 - s) * a + s * b
    paper = np.stack([transition(G, p, q) for p, q in zip(z0, z1)])
    searched = np.stack([search_transition(G, spec, p.astype(np.float64), q.astype(np.float64),
                                           TransitionConfig(seed=seed + i)).clip for i, (p, q) in enumerate(zip(a, b))])
    rows = {}
    for name, clips in ((f"dcmm transition ({DEFAULT_VIA}, default)", searched), ("dcmm transition (paper)", paper),
                        ("linear crossfade", fade), ("source clips", np.concatenate([a, b]))):
        speed, jerk, peak = joint_motion_stats(spec, clips[:world])
        rows[name] = {"foot_sliding": foot_sliding_fraction(spec, clips[:world]), "peak_acceleration": peak,
                      "joint_jerk": jerk, "acceleration": float(np.abs(np.diff(clips, n=2, axis=1)).mean()),
                      "realism": float("nan") if reference is None else float(nearest_distances(clips, reference).mean())}
    return {"pairs": n, "rows": rows}
