"""`make demo`: the main job end to end on the shipped model, with no dataset.

Samples clips, takes key poses from one of them, generates a new clip that contains them
(key-pose search, default method), interpolates and builds a transition between two clips, composes a long
motion, and writes every result as BVH (30 fps) plus one viewer page that plays them side by side.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dcmm.errors import InputError
from dcmm.generate import generate, sample_latents, save_latent, write_motion
from dcmm.io.bvh import format_bvh
from dcmm.io.files import atomic_write_text
from dcmm.modelfile import load_model
from dcmm.models import ModelKind
from dcmm.interpolation import interpolate
from dcmm.search import Key, Segment, method_config, search_keys
from dcmm.search.warp import exact_motion
from dcmm.timeline import compose_continuous
from dcmm.transition import TransitionConfig, make_transition

EXPORT_FPS = 30.0  # what animation tools expect; generation runs at the model's 10 fps
# what run_demo writes into its folder (`dcmm demo` checks them against its model first)
OUTPUTS = ("sample_0.bvh", "sample_1.bvh", "sample_2.bvh", "keypose.bvh", "keypose.latent.json",
           "interpolate_0_1_t0.5.bvh", "transition_0_to_1.bvh", "compose_4_segments.bvh", "index.html")


def run_demo(model: str | None, out: str, seed: int = 0) -> list[Path]:
    m = load_model(model)
    if m.kind is not ModelKind.DCMM:
        raise InputError(f"{model}: the demo samples a DCMM generator, not a {m.kind} model")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"model: {model or 'shipped default'} ({m.info.get('steps', '?')} training steps, "
          f"{m.spec.dim} pose dims, latent {m.latent_dim})")
    z = sample_latents(3, m.latent_dim, seed).numpy().astype(np.float64)
    clips = generate(m.net, z)
    # (name, clip, keys, their frames): the keys are met exactly in the written file
    results: list[tuple[str, np.ndarray, list[Key], list[int]]] = [(f"sample_{i}", c, [], [])
                                                                   for i, c in enumerate(clips)]

    # Key poses: three frames of sample 2, searched from scratch (paper 4.2).
    frames = (4, 15, 26)
    keys = [Key(pose=clips[2][f], label=f"sample_2:{f}") for f in frames]
    r = search_keys(m.net, m.spec, keys, method_config(seed=seed, ordered=True))  # default method, keys in order
    print(f"keypose: 3 keys from sample_2 frames {frames} -> error {r.error:.3f}, landed at {r.key_frames}, "
          f"mean joint-angle error {np.mean(r.key_errors_deg):.2f} deg, {r.iterations} iterations, {r.seconds:.1f} s")
    results.append(("keypose", r.clip, keys, r.key_frames))
    save_latent(out_dir / "keypose.latent.json", r.z, r.detail, model=m, error=r.error)

    results.append(("interpolate_0_1_t0.5", interpolate(m.net, m.spec, z[0], z[1], 0.5), [], []))
    tr = make_transition(m.net, m.spec, z[0], z[1], cfg=TransitionConfig(seed=seed))  # the default: searched
    results.append(("transition_0_to_1", tr.clip, [], []))
    segments = [Segment(z=z[0]), Segment(z=z[1]), Segment(keys=keys), Segment(z=z[2])]
    comp = compose_continuous(m.net, m.spec, segments, cfg=method_config(seed=seed))
    results.append(("compose_4_segments", comp.clip, comp.keys, comp.key_frames))
    print(f"interpolation, transition and a {len(comp.clip) / m.spec.fps:.1f} s continuous composed motion "
          f"(seam errors {', '.join(f'{e:.2f}' for e in comp.seam_errors)})")

    from dcmm.evaluate import foot_sliding_fraction
    from dcmm.viewer import write_viewer_page

    clips_out = np.stack([x for _, x, _, _ in results if len(x) == m.net.frames])
    print(f"foot sliding (frames with a skating planted foot): {foot_sliding_fraction(m.spec, clips_out):.3f} raw, "
          f"{foot_sliding_fraction(m.spec, clips_out, cleanup=True):.3f} after clean-up (written files are cleaned)")

    page, paths = [], []
    for name, x, marked, marks in results:
        p = out_dir / f"{name}.bvh"
        if marks:  # the keys hold exactly in the file (warped after clean-up, at the export rate)
            motion, warp = exact_motion(m.spec, x, marked, marks, EXPORT_FPS, cleanup=True, source=name)
            text = format_bvh(motion)
            atomic_write_text(p, text)
            print(f"{name}.bvh: keys met within {max(k.max_error_after_deg for k in warp.keys):.4f} deg "
                  f"(largest offset {warp.max_offset_deg:.1f} deg, jerk {warp.jerk_added_pct:+.1f} %)")
        else:
            text = write_motion(p, m.spec, x, EXPORT_FPS, cleanup=True)
        paths.append(p)
        page.append((name, text, [int(f * EXPORT_FPS / m.spec.fps) for f in marks]))
    write_viewer_page(page, out_dir / "index.html", title="DCMM demo")
    print(f"wrote {len(paths)} BVH files ({EXPORT_FPS:g} fps) and {out_dir / 'index.html'}")
    return paths
