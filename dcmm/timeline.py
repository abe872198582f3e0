"""Long motions from timelines: segments (latents to reach, keys to contain) joined into one clip.

- :func:`compose`: the paper's way (4.3), a transition between each pair of segment latents,
  crossfaded at the seams;
- :func:`compose_continuous`: each segment continues the motion so far (continuity keys, or the
  searched transition of :mod:`dcmm.transition`), with no jump back in time;
- :func:`compose_timeline`: what a timeline file asks for (:func:`dcmm.search.load_timeline`).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from dcmm.errors import InputError
from dcmm.features import FeatureSpec
from dcmm.models import Decoder
from dcmm.paths import decode_latents, transition
from dcmm.search import Key, SearchConfig, Segment, Timeline, method_config, search_keys

__all__ = ["Composition", "Segment", "compose", "compose_continuous", "compose_timeline", "continuity_keys",
           "crossfade_concat"]


@dataclass
class Composition:
    """A composed long clip, its seams' continuity errors, and the key segments' keys with the frame
    of the long clip where each landed (what the exact-key warp, :func:`dcmm.search.warp.exact_motion`,
    pins; continuity keys are not among them: the crossfade continues the motion itself)."""

    clip: np.ndarray  # (F, D) normalised
    seam_errors: list[float] = field(default_factory=list)
    keys: list[Key] = field(default_factory=list)
    key_frames: list[int] = field(default_factory=list)


def crossfade_concat(parts: list[np.ndarray], overlap: int) -> np.ndarray:
    """Concatenate clips (T_i, D), blending ``overlap`` frames at each seam linearly.

    The root is stored as velocities and yaw rate, so decoding the concatenation integrates one
    continuous root path: position and heading carry across seams with no jump.
    """
    out = parts[0]
    for nxt in parts[1:]:
        k = min(overlap, len(out), len(nxt))
        if k == 0:
            out = np.concatenate([out, nxt])
            continue
        w = np.linspace(0.0, 1.0, k + 2)[1:-1, None]  # (k, 1), excluding the pure ends
        blend = (1 - w) * out[-k:] + w * nxt[:k]
        out = np.concatenate([out[:-k], blend, nxt[k:]])
    return out


def compose(G: Decoder, latents: list[np.ndarray], hold: list[bool] | None = None,
            overlap: int = 4, details: list[np.ndarray | None] | None = None) -> np.ndarray:
    """One long clip through segment latents z_1..z_n: the paper's transition between each pair.

    Each consecutive pair contributes ``transition(z_i, z_{i+1})`` (T frames, starting like z_i's
    clip and ending like z_{i+1}'s); ``hold[i]`` also plays segment i's whole clip before its
    outgoing transition. Seams are crossfaded over ``overlap`` frames. A single segment gives its clip.
    ``details[i]``: segment i's detail code (or None).
    """
    if not latents:
        raise InputError("a timeline needs at least one segment")
    hold = hold or [False] * len(latents)
    details = details or [None] * len(latents)
    clips = [decode_latents(G, z, d)[0] for z, d in zip(latents, details)]
    if len(latents) == 1:
        return clips[0]
    if not 0 <= overlap < len(clips[0]):  # more would blend a whole transition away
        raise InputError(f"overlap must be between 0 and {len(clips[0]) - 1} frames (a clip is {len(clips[0])}), "
                         f"not {overlap}")
    parts = []
    for i in range(len(latents) - 1):
        if hold[i]:
            parts.append(clips[i])
        parts.append(transition(G, latents[i], latents[i + 1], details[i], details[i + 1]))
    if hold[-1]:
        parts.append(clips[-1])
    return crossfade_concat(parts, overlap)


def continuity_keys(tail: np.ndarray) -> list[Key]:
    """Timed keys pinning frames 0..k-1 of a new clip to the last k frames ``tail`` (k, D)."""
    return [Key(pose=p, frame=f, label=f"continuity {f}") for f, p in enumerate(tail)]


def compose_continuous(G: Decoder, spec: FeatureSpec, segments: list[Segment], overlap: int = 4,
                       cfg: SearchConfig | None = None) -> Composition:
    """A long clip whose segments follow each other with no jump back in time.

    The first segment plays its whole clip. Each later segment starts with a search for a latent whose
    first ``overlap`` frames repeat the motion's last ``overlap`` frames (timed continuity keys):
    - a key segment adds its own keys to that search, so its clip both continues the motion and
      contains the keys;
    - a latent segment is reached by the searched transition of :mod:`dcmm.transition` (its default):
      a clip that leaves the motion ``overlap`` frames before its end and ends at the segment's last
      frame, both seams inertialized.
    A key segment's frames replace the overlap with a crossfade. Returns the clip, the continuity
    error of each seam (normalised units: the search's continuity part; for a latent segment, its
    transition's distance to the motion's frames it is matched to, before inertialization) and the
    key segments' keys with their frames in the clip.
    """
    from dcmm.transition import TransitionConfig, search_transition
    if not segments:
        raise InputError("a timeline needs at least one segment")
    cfg = cfg or method_config()
    T = G.frames
    if not 1 <= overlap < T:
        raise InputError(f"overlap must be between 1 and {T - 1} frames, not {overlap}")
    first = segments[0]
    keys, key_frames = [], []
    if first.z is not None:
        out = decode_latents(G, first.z, first.detail)[0]
    else:
        r = search_keys(G, spec, first.keys, cfg)
        out, keys, key_frames = r.clip, list(first.keys), list(r.key_frames)
    seam_errors = []
    for i, seg in enumerate(segments[1:], start=1):
        if seg.z is not None:  # eq. (1) of dcmm.transition with A = the motion's last T frames
            tcfg = TransitionConfig(leave=T - overlap, enter=T - 1, match=min(2, overlap), seed=cfg.seed + i)
            tr = search_transition(G, spec, out[-T:].astype(np.float64), decode_latents(G, seg.z, seg.detail)[0], tcfg)
            seam_errors.append(float(sum(np.linalg.norm(tr.raw[f] - out[len(out) - overlap + f])
                                         for f in range(tcfg.match))))
            out = np.concatenate([out[:len(out) - overlap], tr.clip])
            continue
        cont = continuity_keys(out[-overlap:])
        r = search_keys(G, spec, cont + seg.keys, replace(cfg, seed=cfg.seed + i))
        seam_errors.append(float(sum(np.linalg.norm(r.clip[f] - k.pose) for f, k in enumerate(cont))))
        start = len(out) - overlap  # where the segment's clip begins in the long one
        keys += seg.keys
        key_frames += [start + f for f in r.key_frames[len(cont):]]
        out = crossfade_concat([out, r.clip], overlap)
    return Composition(out, seam_errors, keys, key_frames)


def compose_timeline(G: Decoder, spec: FeatureSpec, timeline: Timeline, cfg: SearchConfig | None = None,
                     seed: int = 0) -> Composition:
    """The long clip of a timeline file, its seam continuity errors (continuous mode; none for
    transitions) and, in continuous mode, where each key segment's keys landed in it. Key segments of
    a "transitions" timeline are searched first (``cfg``) and reached as latents (their keys are not
    frames of the long motion, which passes through or holds their clips); ``seed`` seeds its
    searched transitions."""
    cfg = cfg or method_config()
    if timeline.mode == "continuous":
        return compose_continuous(G, spec, timeline.segments, timeline.overlap, cfg)
    from dcmm.transition import TransitionConfig
    from dcmm.transition import compose as compose_searched

    found = [s if s.z is not None else search_keys(G, spec, s.keys, cfg) for s in timeline.segments]
    latents, details = [f.z for f in found], [f.detail for f in found]
    if timeline.via == "paper":
        return Composition(compose(G, latents, timeline.hold, overlap=timeline.overlap, details=details))
    x, _ = compose_searched(G, spec, latents, timeline.hold, details, TransitionConfig(seed=seed))
    return Composition(x)
