"""What each ``dcmm`` command does: read the parsed flags, call the public API, print what was written.

The flags themselves are declared in :mod:`dcmm.cli.parser`; torch's thread count is set once per
process by :func:`dcmm.cli.main` (``--threads``), never by a command. Every command that writes files
first checks that none of them is one of its inputs (:func:`dcmm.io.files.check_outputs`).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from dcmm.baselines import MMTrainConfig, train_motion_manifold
from dcmm.blender import write_addon_zip
from dcmm.data import MotionDataset, PrepareConfig, prepare
from dcmm.datasummary import format_summary
from dcmm.demo import OUTPUTS as DEMO_OUTPUTS, run_demo
from dcmm.devices import init_distributed
from dcmm.encoder import EncoderTrainConfig, train_motion_encoder, window_labels
from dcmm.errors import InputError
from dcmm.evaluate import EvalConfig, format_report, run_evaluation, write_report
from dcmm.export import OnnxGenerator, export_onnx, spec_path
from dcmm.generate import PAGE_CLIPS, clip_to_motion, generate, sample_latents, save_latent, write_clips, write_motion
from dcmm.io.bvh import read_bvh, write_bvh
from dcmm.io.files import check_outputs, json_safe
from dcmm.mirror import mirror_motion
from dcmm.modelfile import DEFAULT_MODEL, load_companion, load_model
from dcmm.provenance import provenance
from dcmm.models import ModelKind
from dcmm.interpolation import FinishConfig, interpolate
from dcmm.paths import decode_latents, lerp_details, slerp
from dcmm.runsummary import run_summary
from dcmm.search import (check_timed_keys, config_from_options, load_model_code, load_timeline, parse_key, parse_position_key,
                         read_timeline, search_keys)
from dcmm.search.warp import WarpConfig, exact_motion
from dcmm.timeline import compose_timeline
from dcmm.cli.trainargs import DRY_RUN_STEPS, _check_baseline_flags, _dcmm_config, dry_run  # noqa: F401 (parser reads DRY_RUN_STEPS)
from dcmm.train import train
from dcmm.transition import TransitionConfig, make_transition
from dcmm.viewer import write_viewer_page_from_files


# ---- what a command reads and writes, for check_outputs ---------------------------------------

RUN_FILES = ("checkpoint.safetensors", "model.safetensors", "train.log")  # what a trainer writes in its --out
REPORT_FILES = ("report.md", "metrics.json", "quality.png", "support.png", "inbetween.png")  # dcmm.evaluate.report


def _latent_path(out: str | os.PathLike) -> Path:
    """The latent file keypose and interpolate write next to their BVH ``out``: ``X.bvh`` -> ``X.latent.json``,
    any other name gets ``.latent.json`` added (``take.v1`` and ``take.v2`` must not share ``take.latent.json``)."""
    out = Path(out)
    return out.with_suffix(".latent.json") if out.suffix.lower() == ".bvh" else out.with_name(out.name + ".latent.json")


def _bvh_and_latent(out: str | os.PathLike) -> dict:
    """--out and the latent file written next to it (keypose, interpolate), by what each is."""
    return {"--out": out, "the latent file written next to --out": _latent_path(out)}


def _in_folder(out: str | os.PathLike, names) -> dict:
    """The files a command writes into its --out folder, by name."""
    return {f"--out's {name}": Path(out) / name for name in names}


def _model_file(a: argparse.Namespace) -> dict:
    return {"--model": a.model or DEFAULT_MODEL}


def _key_files(keys: list[str], what: str = "--key", base: Path | None = None) -> dict:
    """The file of each key (pose .json, or CLIP.bvh:FRAME[@TARGET]), relative to ``base`` (a timeline's folder)."""
    files = {}
    for key in keys:
        path = key if key.endswith(".json") else key.rpartition(":")[0]
        if path:
            files[f"the file of {what} {key}"] = path if base is None or Path(path).is_absolute() else base / path
    return files


def _timeline_files(path: str, timeline: dict) -> dict:
    """A timeline file and the latent and key files its segments name (relative to its folder)."""
    base, files = Path(path).parent, {"the timeline": path}
    for i, seg in enumerate(timeline["segments"]):
        if "latent" in seg:
            files[f"segment {i}'s latent"] = base / seg["latent"]
        else:
            files |= _key_files(seg["keys"], f"segment {i}'s key", base)
    return files


def _prepare_config(a: argparse.Namespace) -> PrepareConfig:
    """The defaults with the flags given over them: a flag left out is None, and 0 is a value, not "unset"."""
    given = {k: v for k, v in (("fps", a.fps), ("window", a.window), ("stride", a.stride), ("rotation", a.rotation))
             if v is not None}
    return PrepareConfig(**given, source_stride=a.source_stride, split=a.split, mirror=a.mirror,
                         dense_below=PrepareConfig.dense_below if a.stride is None else 0)  # a stride given: as asked


def cmd_prepare(a: argparse.Namespace) -> None:
    check_outputs({"--out": a.out}, {f"source {i + 1}": s for i, s in enumerate(a.sources)} |
                  {"--spec-from": a.spec_from})
    cfg = _prepare_config(a)
    spec = None
    if a.spec_from:
        spec, cfg = _spec_from(a, cfg)
    ds = prepare(a.sources, cfg, progress=not a.quiet, workers=a.workers, spec=spec)
    ds.save(a.out)
    print(format_summary(ds))
    print(f"wrote {a.out}")


def _spec_from(a: argparse.Namespace, cfg):
    """A model's feature spec and the settings it implies (frame rate, rotation features, window)."""
    m = load_model(a.spec_from)
    frames = m.net.cfg.frames
    wanted = {"--fps": (a.fps, m.spec.fps), "--rotation": (a.rotation, m.spec.rotation), "--window": (a.window, frames)}
    for flag, (given, model) in wanted.items():
        if given is not None and given != model:
            raise InputError(f"{flag} {given} contradicts --spec-from {a.spec_from} (the model uses {model}); "
                             f"leave {flag} out")
    return m.spec, replace(cfg, fps=m.spec.fps, rotation=m.spec.rotation, window=frames)


def cmd_view(a: argparse.Namespace) -> None:
    check_outputs({"--out": a.out}, {f"input clip {i + 1}": p for i, p in enumerate(a.bvh)})
    write_viewer_page_from_files(a.bvh, a.out)
    print(f"wrote {a.out}")


def cmd_mirror(a: argparse.Namespace) -> None:
    check_outputs({"--out": a.out}, {"the input BVH": a.bvh})
    motion = read_bvh(a.bvh)
    write_bvh(a.out, mirror_motion(motion))
    print(f"wrote {a.out}: {motion.num_frames} frames mirrored left to right")


# ---- training ----------------------------------------------------------------------------------

def cmd_train(a: argparse.Namespace) -> None:
    resumed = a.resume and (Path(a.out) / "checkpoint.safetensors").exists()  # continues its own files: no --init-from
    check_outputs(_in_folder(a.out, RUN_FILES), {"--data": a.data, "--init-from": None if resumed else a.init_from})
    held = [n for n in ("checkpoint.safetensors", "model.safetensors") if (Path(a.out) / n).exists()]
    if held and not a.resume:  # a new run there would replace the one it holds (a --dry-run too)
        raise InputError(f"{a.out} holds a run ({', '.join(held)}): --resume continues it; choose another --out to "
                         "start a new one (or remove that one)")
    init_distributed(a.device)  # no-op unless launched with torchrun
    ds = MotionDataset.load(a.data)
    kind = ModelKind(a.model)
    if kind is not ModelKind.DCMM:
        _check_baseline_flags(a, kind)
    if kind is ModelKind.MOTION_MANIFOLD:
        mm = MMTrainConfig()
        mm = replace(mm, seed=mm.seed if a.seed is None else a.seed, ckpt_every=a.ckpt_every or mm.ckpt_every)
        mm = replace(mm, steps=a.steps or mm.steps, batch=a.batch or mm.batch)
        train_motion_manifold(ds, a.out, dry_run(kind, mm) if a.dry_run else mm, resume=a.resume)
        return
    if kind is ModelKind.MOTION_ENCODER:
        ec = EncoderTrainConfig()
        ec = replace(ec, seed=ec.seed if a.seed is None else a.seed)
        ec = replace(ec, steps=a.steps or ec.steps, batch=a.batch or ec.batch)
        train_motion_encoder(ds, a.out, dry_run(kind, ec) if a.dry_run else ec)  # minutes: no checkpoints
        print(f"model: {Path(a.out) / 'model.safetensors'}")
        return
    cfg = _dcmm_config(a, ds, Path(a.out) / "checkpoint.safetensors")
    t0 = time.time()
    st = train(ds, a.out, cfg, resume=a.resume, device=a.device)
    if int(os.environ.get("RANK", "0")) == 0:  # torchrun: one summary, once rank 0 has written the model
        print(run_summary(st, ds, a.out, time.time() - t0, quick=a.dry_run))


# ---- generating and editing --------------------------------------------------------------------


def cmd_evaluate(a: argparse.Namespace) -> None:
    outputs = _in_folder(a.out, REPORT_FILES) | _in_folder(Path(a.out) / "encoder", RUN_FILES)  # the encoder's run too
    check_outputs(outputs, _model_file(a) | {"--data": a.data, "--encoder": a.encoder, "--baseline": a.baseline})
    m = load_model(a.model)
    if m.kind is ModelKind.MOTION_ENCODER:
        raise InputError(f"{a.model}: a motion encoder (evaluation features) does not generate motion")
    ds = MotionDataset.load(a.data)
    m.spec.check_layout(ds.spec, a.data)
    if len(ds.window_indices("test")) < 4:  # before minutes of encoder training, not after
        raise InputError(f"{a.data}: the test split has {len(ds.window_indices('test'))} windows; evaluation needs at "
                         "least 4 (prepare more data, or --split time)")
    cfg = EvalConfig(n=a.n, seed=a.seed, train_subsample=a.train_subsample, keypose_queries=a.queries,
                     inbetween_windows=a.inbetween_windows)
    if a.quick:
        cfg.birthday_sizes, cfg.birthday_trials, cfg.keypose_max_iter, cfg.transitions = (10, 20), 4, 20, 8
        cfg.world_clips = 20
    encoder = load_companion(a.encoder, ModelKind.MOTION_ENCODER, ds.spec)
    if encoder is None:
        _, _, contents, styles = window_labels(ds)
        if len(contents) < 2 and len(styles) < 2:  # one class: the encoder's loss is 0 from the start
            raise InputError(f"{a.data}: every file has one content and style label ({contents[0]}, {styles[0]}; labels "
                             "come from names like dataset-2_walk_normal_001.bvh), so no feature encoder can be trained "
                             "on it: give --encoder (the shipped one, for the shipped rig) or name the files by content "
                             "and style")
        print("no motion encoder for this dataset's layout: training one on its train split")
        steps = 20 if a.quick else EncoderTrainConfig.steps
        train_motion_encoder(ds, Path(a.out) / "encoder", EncoderTrainConfig(steps=steps))
        encoder = load_model(Path(a.out) / "encoder" / "model.safetensors")
    baseline = None if a.no_baseline else load_companion(a.baseline, ModelKind.MOTION_MANIFOLD, ds.spec)
    res = run_evaluation(m, ds, cfg, encoder=encoder, baseline=baseline)
    res["provenance"] = provenance(seeds={"seed": cfg.seed}, data=[a.data, a.model or DEFAULT_MODEL])
    write_report(res, a.out)
    print(format_report(res).split("## What the figures mean")[0])
    print(f"wrote {a.out}/{', '.join(REPORT_FILES)}")


def cmd_export_onnx(a: argparse.Namespace) -> None:
    check_outputs({"--out": a.out, "the decoding spec written next to --out": spec_path(a.out)}, _model_file(a))
    out = export_onnx(load_model(a.model), a.out)
    print(f"wrote {out} and {spec_path(out)} (decoding spec)")


def cmd_demo(a: argparse.Namespace) -> None:
    check_outputs(_in_folder(a.out, DEMO_OUTPUTS), _model_file(a))
    run_demo(a.model, a.out, a.seed)


def cmd_sample(a: argparse.Namespace) -> None:
    names = [f"sample_{i:03d}{ext}" for i in range(a.n) for ext in (".bvh", ".latent.json")] + ["index.html"]
    check_outputs(_in_folder(a.out, names), _model_file(a))  # the names write_clips gives prefix "sample"
    m = load_model(a.model)
    if m.kind is not ModelKind.DCMM:
        raise InputError(f"{a.model}: sampling needs a DCMM generator; a {m.kind} model has no latent prior")
    z = sample_latents(a.n, m.latent_dim, a.seed)
    paths = write_clips(m.spec, generate(m.net, z), a.out, prefix="sample", latents=z.numpy(), fps=a.fps,
                        cleanup=a.cleanup, model=m, rotations_only=a.rotations_only)
    shown = "" if len(paths) <= PAGE_CLIPS else f" (it plays the first {PAGE_CLIPS})"
    print(f"wrote {len(paths)} BVH clips and {Path(a.out) / 'index.html'}{shown}")


def _search_config(a: argparse.Namespace, G=None):
    """The chosen method's settings with every search flag the user gave on top (dcmm.search)."""
    return config_from_options(a.method, vars(a), G)


def cmd_keypose(a: argparse.Namespace) -> None:
    check_outputs(_bvh_and_latent(a.out), _model_file(a) | _key_files(a.key or []))
    pos_keys = [parse_position_key(p) for p in a.pos or []]  # checked before the model loads
    m = load_model(a.model)
    keys = [parse_key(m.spec, k, a.joints) for k in a.key or []] + pos_keys
    if not keys:
        raise InputError("give at least one --key or --pos")
    G = m.generator
    cfg = _search_config(a, G)
    check_timed_keys(keys, m.spec.dim)  # two timed keys on one frame: one would be missed
    if a.fps and not a.no_exact:  # or on one frame of the output
        check_timed_keys(keys, m.spec.dim, a.fps, m.spec.fps)
    if a.backend == "onnx":
        if cfg.refine_steps or cfg.gradient_steps or cfg.detail_steps:
            raise InputError(f"--backend onnx has no gradients and these settings use them (method {a.method!r}, "
                             "refinement or detail steps): choose --method paper or restarts without --refine and "
                             "--detail-steps, or use --backend torch")
        G = OnnxGenerator(m)
    r = search_keys(G, m.spec, keys, cfg)
    warp = None
    if a.no_exact:
        write_motion(a.out, m.spec, r.clip, a.fps, a.cleanup, a.rotations_only)
    else:  # the keys win: warped after clean-up and resampling, at the output rate
        warp, _ = _write_exact(a, m, r.clip, keys, r.key_frames)
        _warn_unmet(keys, warp)
    latent = _latent_path(a.out)
    save_latent(latent, r.z, r.detail, model=m, error=r.error, keys=[k.label for k in keys])
    if a.json:
        report = json_safe(r.to_json() | {"method": a.method, "bvh": str(a.out), "latent": str(latent),
                                           "warp": None if warp is None else warp.to_json()})
        print(json.dumps(report, allow_nan=False))
        return
    print(f"error {r.error:.4f} after {r.iterations} iterations ({r.seconds:.2f} s, method {a.method}); "
          f"wrote {a.out} and {latent}")
    for i, (k, f, e, cm) in enumerate(zip(keys, r.key_frames, r.key_errors_deg, r.key_errors_cm)):
        err = f"{cm:.1f} cm from the target" if k.pose is None else f"mean joint-angle error {e:.2f} deg"
        if warp is not None:
            w = warp.keys[i]
            before = f"{w.position_before_cm:.1f} cm" if k.pose is None else f"{w.error_before_deg:.2f} deg"
            after = f"{w.position_after_cm:.2f} cm" if k.pose is None else f"{w.max_error_after_deg:.4f} deg"
            err += (f"; warped: {before} -> {after} (largest offset {w.max_offset_deg:.1f} deg, "
                    f"jerk {w.jerk_added_pct:+.1f} % near the key)")
        where = f"frame {f}" if warp is None else f"frame {warp.keys[i].frame} of {a.out} (model frame {f})"
        print(f"  key {k.label}: landed at {where}, {err}")
    if warp is not None:
        print(f"  warp: jerk {warp.jerk_added_pct:+.1f} % over the clip, largest offset {warp.max_offset_deg:.1f} deg")


def _load_pair(a, outputs: dict):
    """The model and the (z, detail code or None) of latent files A and B, checked against it; first,
    that none of the command's ``outputs`` is one of those three files."""
    check_outputs(outputs, _model_file(a) | {"latent A": a.a, "latent B": a.b})
    m = load_model(a.model)
    return m, load_model_code(m, a.a), load_model_code(m, a.b)


def cmd_interpolate(a: argparse.Namespace) -> None:
    if not 0.0 <= a.t <= 1.0:
        raise InputError(f"--t must be in [0, 1], not {a.t}")
    m, (z0, d0), (z1, d1) = _load_pair(a, _bvh_and_latent(a.out))
    finish = FinishConfig(edge=a.edge, smooth=a.smooth, pin_feet=not a.free_feet)
    write_motion(a.out, m.spec, interpolate(m.generator, m.spec, z0, z1, a.t, d0, d1, finish), a.fps, a.cleanup,
                 a.rotations_only)
    save_latent(_latent_path(a.out), slerp(z0, z1, a.t), lerp_details(m.generator, d0, d1, a.t), model=m)
    print(f"wrote {a.out}")


def cmd_transition(a: argparse.Namespace) -> None:
    m, (z0, d0), (z1, d1) = _load_pair(a, {"--out": a.out})
    cfg = TransitionConfig(via=a.via, frames=a.frames, leave=a.leave, enter=a.enter, match=a.match, blend=a.blend,
                           feet=a.feet, edge=a.edge, smooth=a.smooth, pin_feet=not a.free_feet, seed=a.seed)
    tr = make_transition(m.net, m.spec, z0, z1, d0, d1, cfg)
    x = tr.motion(decode_latents(m.net, z0, d0)[0], decode_latents(m.net, z1, d1)[0]) if a.whole else tr.clip
    motion = clip_to_motion(m.spec, x, a.fps, cleanup=a.cleanup)
    write_bvh(a.out, motion, a.rotations_only)
    err = f", key error {tr.key_error_deg:.2f} deg before inertialization" if a.via == "search" else ""
    print(f"wrote {a.out}: {_written(motion, len(x), m.spec.fps)} (--via {a.via}: leaves A at frame {tr.leave}, "
          f"enters B at frame {tr.enter}, in the model's frames{err})")


def _written(motion, model_frames: int, model_fps: float) -> str:
    """"N frames (S s) at F fps" of a written motion, with the model's frame count where the rate differs."""
    own = f"; {model_frames} at the model's {model_fps:g} fps" if abs(motion.fps - model_fps) > 1e-6 else ""
    return f"{motion.num_frames} frames ({motion.num_frames / motion.fps:.1f} s) at {motion.fps:.4g} fps{own}"


def _warn_unmet(keys: list, warp) -> None:
    """A warning line per key the warp could not meet: a joint position out of the skeleton's reach, or
    two keys on one output frame (every other key holds exactly)."""
    for k, w in zip(keys, warp.keys):
        off = w.position_after_cm if k.pose is None else w.max_error_after_deg
        if off > (1.0 if k.pose is None else 0.1):
            unit, why = ("cm", "out of the skeleton's reach") if k.pose is None else ("deg", "another key holds there")
            print(f"warning: key {k.label} is not met: {off:.2f} {unit} from its target at output frame {w.frame} "
                  f"({why})", file=sys.stderr)


def _write_exact(a: argparse.Namespace, m, clip, keys: list, frames: list[int]):
    """Write ``clip`` to ``a.out`` warped so that every key holds at its frame (after clean-up and
    resampling, at the output rate: the keys win); returns the warp's report and the written motion."""
    motion, warp = exact_motion(m.spec, clip, keys, frames, a.fps, a.cleanup, WarpConfig(fade=a.warp_fade))
    write_bvh(a.out, motion, a.rotations_only)
    return warp, motion


def cmd_compose(a: argparse.Namespace) -> None:
    checked = read_timeline(a.timeline)  # before the model loads
    check_outputs({"--out": a.out}, _model_file(a) | _timeline_files(a.timeline, checked))
    m = load_model(a.model)
    timeline = load_timeline(a.timeline, m, checked)
    cfg = _search_config(a, m.generator)
    comp = compose_timeline(m.generator, m.spec, timeline, cfg, seed=cfg.seed)
    x = comp.clip
    if timeline.mode == "continuous":
        print(f"seam continuity errors: {', '.join(f'{e:.3f}' for e in comp.seam_errors) or 'none'}")
    if comp.keys and not a.no_exact:  # the key segments' keys win, as in keypose
        warp, motion = _write_exact(a, m, x, comp.keys, comp.key_frames)
        print(f"keys of the key segments met within {max(k.max_error_after_deg for k in warp.keys):.4f} deg "
              f"(before the warp up to {max(k.error_before_deg for k in warp.keys):.2f} deg; largest offset "
              f"{warp.max_offset_deg:.1f} deg, jerk {warp.jerk_added_pct:+.1f} %)")
        _warn_unmet(comp.keys, warp)
    else:
        motion = clip_to_motion(m.spec, x, a.fps, cleanup=a.cleanup)
        write_bvh(a.out, motion, a.rotations_only)
    print(f"wrote {a.out}: {_written(motion, len(x), m.spec.fps)} from {len(timeline.segments)} segments "
          f"({timeline.mode})")


def cmd_serve(a: argparse.Namespace) -> None:
    from dcmm.server.serve import serve

    serve(a.model, a.data, a.host, a.port, a.allow_host)


def cmd_blender_addon(a: argparse.Namespace) -> None:
    try:
        path = write_addon_zip(a.out)
    except ValueError as e:
        raise InputError(str(e)) from None
    print(f"wrote {path}: in Blender 4.2-4.5, Preferences > Add-ons > Install from Disk, enable "
          "'DCMM motion in-betweening', start `dcmm serve`, then 3D View > Sidebar > DCMM")
