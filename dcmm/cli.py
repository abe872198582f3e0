"""The ``dcmm`` command line. Flags live here only; every command calls the public API."""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from dcmm.errors import DCMMError, InputError
from dcmm.models import ModelKind

EXPORT_FPS = (1.0, 240.0)  # export frame rates (the server's range too)


# ---- argument types: a bad value is one argparse error line naming the flag


def _finite(text: str) -> float:
    v = float(text)  # argparse reports a ValueError as "invalid _finite value"
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def _positive(text: str) -> float:
    v = _finite(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def _non_negative(text: str) -> float:
    v = _finite(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def _count(low: int):
    """An integer argument of at least ``low``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{text!r} must be >= {low}")
        return v
    parse.__name__ = f"integer >= {low}"
    return parse


def _at_least(low: float, above: bool = False):
    """A finite number of at least ``low`` (greater than it with ``above``)."""
    def parse(text: str) -> float:
        v = _finite(text)
        if v < low or (above and v == low):
            raise argparse.ArgumentTypeError(f"{text!r} must be {'>' if above else '>='} {low:g}")
        return v
    parse.__name__ = f"number {'>' if above else '>='} {low:g}"
    return parse


def _export_fps(text: str) -> float:
    v = _finite(text)
    if not EXPORT_FPS[0] <= v <= EXPORT_FPS[1]:
        raise argparse.ArgumentTypeError(f"{text!r} is outside {EXPORT_FPS[0]:g}-{EXPORT_FPS[1]:g} fps")
    return v


def _json_safe(value):
    """``value`` with every non-finite float replaced by None (JSON has no NaN or Infinity)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _cmd_prepare(a: argparse.Namespace) -> None:
    from dcmm.data import PrepareConfig, format_summary, prepare

    cfg = PrepareConfig(fps=a.fps or 10.0, window=a.window or 30, stride=a.stride or 10, source_stride=a.source_stride,
                        rotation=a.rotation or "euler", split=a.split,
                        dense_below=0 if a.stride else PrepareConfig.dense_below)  # a stride given: as asked
    spec = None
    if a.spec_from:
        spec, cfg = _spec_from(a, cfg)
    ds = prepare(a.sources, cfg, progress=not a.quiet, workers=a.workers, spec=spec)
    ds.save(a.out)
    print(format_summary(ds))
    print(f"wrote {a.out}")


def _spec_from(a: argparse.Namespace, cfg):
    """A model's feature spec and the settings it implies (frame rate, rotation features, window)."""
    from dataclasses import replace

    from dcmm.modelfile import load_model

    m = load_model(a.spec_from)
    frames = m.net.cfg.frames
    wanted = {"--fps": (a.fps, m.spec.fps), "--rotation": (a.rotation, m.spec.rotation), "--window": (a.window, frames)}
    for flag, (given, model) in wanted.items():
        if given is not None and given != model:
            raise InputError(f"{flag} {given} contradicts --spec-from {a.spec_from} (the model uses {model}); "
                             f"leave {flag} out")
    return m.spec, replace(cfg, fps=m.spec.fps, rotation=m.spec.rotation, window=frames)


def _cmd_view(a: argparse.Namespace) -> None:
    from dcmm.viewer import write_viewer_page_from_files

    write_viewer_page_from_files(a.bvh, a.out)
    print(f"wrote {a.out}")


def _cmd_train(a: argparse.Namespace) -> None:
    import torch

    from dcmm.data import MotionDataset
    from dcmm.train import (TrainConfig, check_init_config, check_resume_config, checkpoint_config, checkpoint_step,
                            init_distributed, train)

    torch.set_num_threads(a.threads)
    init_distributed(a.device)  # no-op unless launched with torchrun
    ds = MotionDataset.load(a.data)
    kind = ModelKind(a.model)
    if kind is ModelKind.MOTION_MANIFOLD:
        from dcmm.baselines import MMTrainConfig, train_motion_manifold

        mm = MMTrainConfig(seed=a.seed, ckpt_every=a.ckpt_every)
        mm.steps, mm.batch = a.steps or mm.steps, a.batch or mm.batch
        if a.dry_run:
            mm.steps, mm.ckpt_every, mm.log_every = 4, 2, 1
        train_motion_manifold(ds, a.out, mm, resume=a.resume)
        return
    if kind is ModelKind.MOTION_ENCODER:
        from dcmm.encoder import EncoderTrainConfig, train_motion_encoder

        ec = EncoderTrainConfig(seed=a.seed)
        ec.steps, ec.batch = a.steps or ec.steps, a.batch or ec.batch
        if a.dry_run:
            ec.steps, ec.log_every = 4, 1
        train_motion_encoder(ds, a.out, ec)  # minutes: no checkpoints, a rerun starts over
        print(f"model: {Path(a.out) / 'model.safetensors'}")
        return
    ckpt = Path(a.out) / "checkpoint.safetensors"
    arch = {"g_widths": a.g_widths, "g_kernel": a.g_kernel, "d_widths": a.d_widths}
    if a.resume and ckpt.exists():
        cfg = checkpoint_config(ckpt)  # continue exactly with the settings the run started with
        check_resume_config(ckpt, cfg, arch | {"bf16": True if a.bf16 else None})
        if a.steps:
            cfg.steps = a.steps
    else:
        if a.init_from:
            check_init_config(a.init_from, ds, arch)
        steps, lr = _train_defaults(a)
        cfg = TrainConfig(loss=a.loss, steps=steps, batch=a.batch or 64, lr=lr, seed=a.seed,
                          bf16=a.bf16, ema=a.ema, ckpt_every=a.ckpt_every, preview_every=a.preview_every,
                          r1_weight=a.r1, init_from=a.init_from,
                          **{k: tuple(v) if isinstance(v, list) else v for k, v in arch.items() if v is not None})
    if a.dry_run:  # 4 more steps (after a resumed checkpoint's), so that the model file named is written
        done = checkpoint_step(ckpt) if a.resume and ckpt.exists() else 0
        cfg.steps, cfg.ckpt_every, cfg.preview_every, cfg.log_every = done + 4, 2, 4, 1
    t0 = time.time()
    st = train(ds, a.out, cfg, resume=a.resume, device=a.device)
    if int(os.environ.get("RANK", "0")) == 0:  # torchrun: one summary, once rank 0 has written the model
        from dcmm.runsummary import run_summary

        print(run_summary(st, ds, a.out, time.time() - t0, quick=a.dry_run))


def _train_defaults(a: argparse.Namespace) -> tuple[int, float]:
    """Steps and learning rate: the flags, else the from-scratch or the fine-tuning defaults."""
    from dcmm.train import FINETUNE_LR, FINETUNE_STEPS

    if a.init_from:
        return a.steps or FINETUNE_STEPS, a.lr or FINETUNE_LR
    return a.steps or 100_000, a.lr or 1e-4


def _cmd_evaluate(a: argparse.Namespace) -> None:
    import torch

    from dcmm.data import MotionDataset
    from dcmm.evaluate import EvalConfig, format_report, run_evaluation, write_report
    from dcmm.modelfile import load_model, load_companion

    torch.set_num_threads(a.threads)
    m = load_model(a.model)
    if m.kind is ModelKind.MOTION_ENCODER:
        raise InputError(f"{a.model}: a motion encoder (evaluation features) does not generate motion")
    ds = MotionDataset.load(a.data)
    m.spec.check_layout(ds.spec, a.data)
    cfg = EvalConfig(n=a.n, seed=a.seed, train_subsample=a.train_subsample, keypose_queries=a.queries,
                     inbetween_windows=a.inbetween_windows)
    if a.quick:
        cfg.birthday_sizes, cfg.birthday_trials, cfg.keypose_max_iter, cfg.transitions = (10, 20), 4, 20, 8
        cfg.world_clips = 20
    encoder = load_companion(a.encoder, ModelKind.MOTION_ENCODER, ds.spec)
    if encoder is None:
        from dcmm.encoder import EncoderTrainConfig, train_motion_encoder

        print("no motion encoder for this dataset's layout: training one on its train split")
        steps = 20 if a.quick else EncoderTrainConfig.steps
        train_motion_encoder(ds, Path(a.out) / "encoder", EncoderTrainConfig(steps=steps))
        encoder = load_model(Path(a.out) / "encoder" / "model.safetensors")
    baseline = None if a.no_baseline else load_companion(a.baseline, ModelKind.MOTION_MANIFOLD, ds.spec)
    res = run_evaluation(m, ds, cfg, encoder=encoder, baseline=baseline)
    write_report(res, a.out)
    print(format_report(res).split("## What the figures mean")[0])
    print(f"wrote {a.out}/report.md, metrics.json, quality.png, support.png, inbetween.png")


def _cmd_export_onnx(a: argparse.Namespace) -> None:
    from dcmm.export import export_onnx
    from dcmm.modelfile import load_model

    out = export_onnx(load_model(a.model), a.out)
    print(f"wrote {out} and {out.with_suffix('.json')} (decoding spec)")


def _cmd_demo(a: argparse.Namespace) -> None:
    from dcmm.demo import run_demo

    run_demo(a.model, a.out, a.seed)


def _cmd_sample(a: argparse.Namespace) -> None:
    from dcmm.generate import generate, sample_latents, write_clips
    from dcmm.modelfile import load_model

    m = load_model(a.model)
    if m.kind is not ModelKind.DCMM:
        raise InputError(f"{a.model}: sampling needs a DCMM generator; a {m.kind} model has no latent prior")
    z = sample_latents(a.n, m.latent_dim, a.seed)
    paths = write_clips(m.spec, generate(m.net, z), a.out, prefix="sample", latents=z.numpy(), fps=a.fps,
                        cleanup=a.cleanup, model=m)
    print(f"wrote {len(paths)} BVH clips and {Path(a.out) / 'index.html'}")


def _search_config(a: argparse.Namespace, G=None):
    """The chosen method's settings with every search flag the user gave on top (dcmm.search)."""
    from dcmm.search import config_from_options

    return config_from_options(a.method, vars(a), G)


def _cmd_keypose(a: argparse.Namespace) -> None:
    from dcmm.generate import save_latent, write_motion
    from dcmm.modelfile import load_model
    from dcmm.search import parse_key, parse_position_key, search_keys

    pos_keys = [parse_position_key(p) for p in a.pos or []]  # checked before the model loads
    m = load_model(a.model)
    keys = [parse_key(m.spec, k, a.joints) for k in a.key or []] + pos_keys
    if not keys:
        raise InputError("give at least one --key or --pos")
    G = m.generator
    cfg = _search_config(a, G)
    if a.backend == "onnx":
        from dcmm.export import OnnxGenerator

        if cfg.refine_steps or cfg.gradient_steps or cfg.detail_steps:
            raise InputError(f"--backend onnx has no gradients and these settings use them (method {a.method!r}, "
                             "refinement or detail steps): choose --method paper or restarts without --refine and "
                             "--detail-steps, or use --backend torch")
        G = OnnxGenerator(m)
    r = search_keys(G, m.spec, keys, cfg)
    warp = None
    if a.no_exact:
        write_motion(a.out, m.spec, r.clip, a.fps, a.cleanup)
    else:  # the keys win: warped after clean-up and resampling, at the output rate
        from dcmm.io.bvh import format_bvh
        from dcmm.io.files import atomic_write_text
        from dcmm.search.warp import WarpConfig, exact_motion

        motion, warp = exact_motion(m.spec, r.clip, keys, r.key_frames, a.fps, a.cleanup, WarpConfig(fade=a.warp_fade))
        atomic_write_text(a.out, format_bvh(motion))
    latent = Path(a.out).with_suffix(".latent.json")
    save_latent(latent, r.z, r.detail, model=m, error=r.error, keys=[k.label for k in keys])
    if a.json:
        report = _json_safe(r.to_json() | {"method": a.method, "bvh": str(a.out), "latent": str(latent),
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
        print(f"  key {k.label}: landed at frame {f}, {err}")
    if warp is not None:
        print(f"  warp: jerk {warp.jerk_added_pct:+.1f} % over the clip, largest offset {warp.max_offset_deg:.1f} deg")


def _load_pair(a):
    """The model and the (z, detail code or None) of latent files A and B, checked against it."""
    from dcmm.modelfile import load_model
    from dcmm.search import load_model_code

    m = load_model(a.model)
    return m, load_model_code(m, a.a), load_model_code(m, a.b)


def _cmd_interpolate(a: argparse.Namespace) -> None:
    from dcmm.generate import save_latent, write_motion
    from dcmm.interpolation import FinishConfig, interpolate
    from dcmm.paths import lerp_details, slerp

    if not 0.0 <= a.t <= 1.0:
        raise InputError(f"--t must be in [0, 1], not {a.t}")
    m, (z0, d0), (z1, d1) = _load_pair(a)
    finish = FinishConfig(edge=a.edge, smooth=a.smooth, pin_feet=not a.free_feet)
    write_motion(a.out, m.spec, interpolate(m.generator, m.spec, z0, z1, a.t, d0, d1, finish), a.fps, a.cleanup)
    save_latent(Path(a.out).with_suffix(".latent.json"), slerp(z0, z1, a.t), lerp_details(m.generator, d0, d1, a.t),
                model=m)
    print(f"wrote {a.out}")


def _cmd_transition(a: argparse.Namespace) -> None:
    from dcmm.generate import write_motion
    from dcmm.paths import decode
    from dcmm.transition import TransitionConfig, make_transition

    m, (z0, d0), (z1, d1) = _load_pair(a)
    cfg = TransitionConfig(via=a.via, frames=a.frames, leave=a.leave, enter=a.enter, match=a.match, blend=a.blend,
                           feet=a.feet, edge=a.edge, smooth=a.smooth, pin_feet=not a.free_feet, seed=a.seed)
    tr = make_transition(m.net, m.spec, z0, z1, d0, d1, cfg)
    x = tr.motion(decode(m.net, z0, d0)[0], decode(m.net, z1, d1)[0]) if a.whole else tr.clip
    write_motion(a.out, m.spec, x, a.fps, a.cleanup)
    err = f", key error {tr.key_error_deg:.2f} deg before inertialization" if a.via == "search" else ""
    print(f"wrote {a.out}: {len(x)} frames (--via {a.via}: leaves A at frame {tr.leave}, enters B at frame "
          f"{tr.enter}{err})")


def _cmd_compose(a: argparse.Namespace) -> None:
    from dcmm.generate import write_motion
    from dcmm.modelfile import load_model
    from dcmm.search import load_timeline, read_timeline
    from dcmm.timeline import compose_timeline

    checked = read_timeline(a.timeline)  # before the model loads
    m = load_model(a.model)
    timeline = load_timeline(a.timeline, m, checked)
    cfg = _search_config(a, m.generator)
    x, seams = compose_timeline(m.generator, m.spec, timeline, cfg, seed=cfg.seed)
    if timeline.mode == "continuous":
        print(f"seam continuity errors: {', '.join(f'{e:.3f}' for e in seams) or 'none'}")
    write_motion(a.out, m.spec, x, a.fps, a.cleanup)
    print(f"wrote {a.out}: {len(x)} frames ({len(x) / m.spec.fps:.1f} s) from {len(timeline.segments)} segments "
          f"({timeline.mode})")


def _cmd_serve(a: argparse.Namespace) -> None:
    import torch
    import uvicorn

    from dcmm.server.app import create_app, serve_hosts, token_file, write_token_file

    hosts, loopback = serve_hosts(a.host, a.allow_host)
    if not loopback:
        print(f"dcmm serve: warning: listening on {a.host}, reachable from other machines; every request needs "
              f"the token below, and Host must be one of {hosts}", file=sys.stderr)
    torch.set_num_threads(a.threads)
    app = create_app(a.model, a.data, allowed_hosts=hosts, open_session=loopback)
    shown = f"[{a.host}]" if ":" in a.host else a.host
    url = f"http://{shown}:{a.port}/"
    path = write_token_file(token_file(a.port), url, app.state.token)
    print(f"DCMM editor: {url}#token={app.state.token}  (API description: /openapi.json)")
    print(f"token for scripts (header X-DCMM-Token): {app.state.token}  (also in {path}, owner-only)")
    try:
        uvicorn.run(app, host=a.host, port=a.port, log_level="warning")
    finally:
        path.unlink(missing_ok=True)


def _add_search_flags(s) -> None:
    """--method, then one flag per search option, each derived from its one declaration in
    :mod:`dcmm.search.config` (name, help, smallest value; older spellings kept as aliases)."""
    from dcmm.search.config import DEFAULT_METHOD, METHOD_HELP, METHODS, search_options

    s.add_argument("--method", choices=sorted(METHODS), default=DEFAULT_METHOD, help=METHOD_HELP)
    for option in search_options():
        _add_option_flag(s, option)


def _add_option_flag(s, spec) -> None:
    """The flag of one search option (a :class:`dcmm.search.OptionSpec`); not given, it is None (the method's)."""
    o = spec.option
    flags = [f"--{spec.name.replace('_', '-')}", *o.aliases]
    text = o.help.replace("%", "%%")
    if spec.type is bool:
        if o.negation:
            s.add_argument(f"--{o.negation.replace('_', '-')}", dest=o.negation, action="store_true", default=None,
                           help=o.negation_help.replace("%", "%%"))
            text += "; kept for old scripts"
        s.add_argument(*flags, dest=spec.name, action="store_true", default=None, help=text)
    elif o.choices:
        s.add_argument(*flags, dest=spec.name, choices=o.choices, default=None, help=text)
    else:
        s.add_argument(*flags, dest=spec.name, type=_option_type(spec), default=None, help=text)


def _option_type(spec):
    """The argument type of a numeric search option: its smallest value checked, like every CLI number."""
    o = spec.option
    if spec.type is int:
        return int if o.low is None else _count(int(o.low))
    if o.low is None:
        return _finite
    if o.low == 0:
        return _positive if o.above else _non_negative
    return _at_least(o.low, o.above)


def _add_out_flags(s) -> None:
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--out", required=True, help="BVH file to write")
    s.add_argument("--fps", type=_export_fps, default=None, help="export frame rate, 1-240 (e.g. 30 or 60; slerp)")
    s.add_argument("--cleanup", action="store_true", help="remove foot sliding (contacts + two-bone leg IK)")


def _cmd_blender_addon(a: argparse.Namespace) -> None:
    from dcmm.blender import write_addon_zip

    try:
        path = write_addon_zip(a.out)
    except ValueError as e:
        raise InputError(str(e)) from None
    print(f"wrote {path}: in Blender 4.2-4.5, Preferences > Add-ons > Install from Disk, enable "
          "'DCMM motion in-betweening', start `dcmm serve`, then 3D View > Sidebar > DCMM")


def _add_finish_flags(s: argparse.ArgumentParser) -> None:
    from dcmm.interpolation import FinishConfig

    d = FinishConfig()
    s.add_argument("--edge", type=_count(0), default=d.edge, help="frames at each end of the generated clip replaced "
                                                              "by extrapolation (its jerkiest; 0 = play them)")
    s.add_argument("--smooth", type=_non_negative, default=d.smooth, help="std in frames of the low-pass on the clip "
                                                                   "(0 = none)")
    s.add_argument("--free-feet", action="store_true", help="do not pin planted feet (they slide as generated)")


def _add_transition_flags(s: argparse.ArgumentParser) -> None:
    from dcmm.transition import DEFAULT_VIA, VIAS, TransitionConfig

    d = TransitionConfig()
    s.add_argument("--via", choices=VIAS, default=DEFAULT_VIA,
                   help="search (default): a searched clip continuing A and leading into B, low-passed, seams "
                        "inertialized, feet pinned; paper: frame t of G(z(s_t)), linear s_t (paper 4.3); eased: "
                        "smoothstep s_t; path: a latent path optimised for low acceleration "
                        "(benchmarks/transitions.py measures each)")
    s.add_argument("--frames", type=_count(1), default=None, help="transition length in frames (search; default one clip)")
    s.add_argument("--leave", type=_count(0), default=None, help="frame of A where the transition begins "
                                                            "(search default: T - match - edge; paper: 0)")
    s.add_argument("--enter", type=_count(0), default=None, help="frame of B where it ends (search default: "
                                                            "match - 1 + edge; paper: T - 1)")
    s.add_argument("--match", type=_count(1), default=d.match, help="frames pinned to A and to B at each end (search)")
    s.add_argument("--blend", type=_non_negative, default=d.blend, help="frames over which each seam's offset decays "
                                                                 "(search; 0 = no inertialization)")
    s.add_argument("--feet", type=_non_negative, default=d.feet, help="weight of the foot-skating penalty on the searched "
                                                               "clip (search; 0 = none)")
    s.add_argument("--edge", type=_count(0), default=d.edge, help="frames at each end of a generated clip not played "
                                                              "as generated (search; its jerkiest; 0 = play them)")
    s.add_argument("--smooth", type=_non_negative, default=d.smooth, help="std in frames of the low-pass on the "
                                                                   "searched clip (search; 0 = none)")
    s.add_argument("--free-feet", action="store_true", help="do not pin planted feet through the transition (search)")
    s.add_argument("--seed", type=int, default=0, help="seed of the search")
    s.add_argument("--whole", action="store_true", help="write A up to the transition, the transition and B after it")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dcmm", description="Generate and edit motion through a compact GAN latent space.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("prepare", help="BVH folders/files/zips -> one dataset file of training windows")
    s.add_argument("sources", nargs="+", help="BVH files, folders (searched recursively) or .zip archives")
    s.add_argument("--out", required=True, help="dataset file to write (.safetensors)")
    s.add_argument("--fps", type=_positive, default=None, help="target frame rate (default and paper: 10)")
    s.add_argument("--window", type=int, default=None, help="frames per window (default and paper: 30 = 3 s)")
    s.add_argument("--stride", type=int, default=None,
                   help="window stride in target frames (paper: 10; default 10, or dense windows below 2,000 windows)")
    s.add_argument("--source-stride", type=int, default=None,
                   help="dense windows: stride in source frames, using every sampling phase (1 = all)")
    s.add_argument("--rotation", choices=["euler", "6d"], default=None, help="joint rotation features (default euler)")
    s.add_argument("--split", choices=["auto", "files", "time", "none"], default="auto",
                   help="test split: whole files, the end of each take, or none (auto: files from 20 files up, else time)")
    s.add_argument("--spec-from", default=None,
                   help="encode with this model's feature spec (Euler orders, channels, scaling, fps, window): "
                        "data for `dcmm train --init-from` the same model")
    s.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(fn=_cmd_prepare)

    s = sub.add_parser("view", help="write a self-contained HTML page that plays BVH clips side by side")
    s.add_argument("bvh", nargs="+", help="BVH files")
    s.add_argument("--out", required=True, help="HTML page to write")
    s.set_defaults(fn=_cmd_view)

    s = sub.add_parser("train", help="train a DCMM GAN (or the Motion Manifold baseline) on a prepared dataset")
    s.add_argument("--data", required=True, help="dataset file from `dcmm prepare`")
    s.add_argument("--out", required=True, help="run folder (checkpoint, model, log, previews)")
    s.add_argument("--model", choices=[k.value for k in ModelKind], default=ModelKind.DCMM.value,
                   help="what to train: the GAN, the Motion Manifold baseline, or the evaluation's feature encoder")
    s.add_argument("--loss", choices=["sn", "wgan-gp"], default="sn",
                   help="sn: paper's loss, 1 D step per G step; wgan-gp: 5 D steps, gradient penalty")
    s.add_argument("--steps", type=int, default=None, help="generator steps (default 100000; 3000 with --init-from; motion-manifold: 6000 updates)")
    s.add_argument("--batch", type=int, default=None, help="minibatch size (DCMM default and paper: 64; motion-manifold: 16)")
    s.add_argument("--lr", type=float, default=None, help="Adam learning rate (paper and default: 1e-4; 5e-5 with --init-from)")
    s.add_argument("--init-from", default=None,
                   help="start from a model file (G and EMA, fresh D) or a checkpoint (G, D, EMA); data prepared "
                        "with `dcmm prepare --spec-from` it. Defaults then: 3000 steps, lr 5e-5")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--bf16", action="store_true", help="bf16 autocast (fast with AMX or CUDA, slow on AVX2); "
                   "never switched on by the machine, and a resumed run keeps its precision")
    s.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (CUDA when available); "
                   "a checkpoint resumes on any device")
    s.add_argument("--g-widths", type=int, nargs=5, default=None, metavar="W",
                   help="generator stage widths (default 128 128 96 96 64; the wide model: 256 256 128 128 64)")
    s.add_argument("--g-kernel", type=int, default=None, help="generator temporal kernel (default 3; wide: 5)")
    s.add_argument("--d-widths", type=int, nargs="+", default=None, metavar="W",
                   help="discriminator stage widths (default 64 128 128)")
    s.add_argument("--ema", type=float, default=0.999, help="EMA decay of generator weights (0 = off)")
    s.add_argument("--r1", type=float, default=0.0, help="R1 penalty weight (0 = off)")
    s.add_argument("--ckpt-every", type=int, default=2000, help="steps between checkpoints")
    s.add_argument("--preview-every", type=int, default=10_000, help="steps between previews (0 = off)")
    s.add_argument("--threads", type=int, default=1, help="torch threads (leave a core free for other work)")
    s.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.safetensors")
    s.add_argument("--dry-run", action="store_true", help="4 steps with checkpoints and a preview (smoke test)")
    s.set_defaults(fn=_cmd_train)

    s = sub.add_parser("sample", help="write N generated clips (BVH + latents) and a viewer page")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--n", type=_count(1), default=8, help="number of clips")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=int, default=0, help="random seed (same seed, same clips)")
    s.add_argument("--fps", type=_export_fps, default=None, help="export frame rate, 1-240 (e.g. 30 or 60; slerp)")
    s.add_argument("--cleanup", action="store_true", help="remove foot sliding (contacts + two-bone leg IK)")
    s.set_defaults(fn=_cmd_sample)

    s = sub.add_parser("keypose", help="generate a clip that contains the given key poses (CMA-ES)")
    s.add_argument("--key", action="append", default=None,
                   help="CLIP.bvh:FRAME (any frame), CLIP.bvh:FRAME@TARGET (timed) or a pose .json; repeat")
    s.add_argument("--pos", action="append", default=None,
                   help="joint-position key JOINT:FRAME:X,Y,Z in cm (FRAME '*' = any), clip frame; repeat")
    s.add_argument("--joints", nargs="+", default=None, help="partial keys: only these joints count ('root' too)")
    s.add_argument("--backend", choices=["torch", "onnx"], default="torch",
                   help="run the generator in PyTorch or onnxruntime during CMA-ES (see benchmarks/inference.py)")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.add_argument("--no-exact", action="store_true",
                   help="write the generator's result as it is (default: warped so that every key holds exactly)")
    s.add_argument("--warp-fade", type=_non_negative, default=1.0,
                   help="seconds over which the exact-key warp fades out beyond the first and last key")
    _add_out_flags(s)
    _add_search_flags(s)
    s.set_defaults(fn=_cmd_keypose)

    for name, helptext, fn in (("interpolate", "the clip of a latent between A and B (slerp)", _cmd_interpolate),
                               ("transition", "a transition clip from latent A to latent B", _cmd_transition)):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("a", help="latent file A (.latent.json from sample, keypose or the server)")
        s.add_argument("b", help="latent file B")
        if name == "interpolate":
            s.add_argument("--t", type=_finite, required=True, help="position between A (0) and B (1)")
            _add_finish_flags(s)
        else:
            _add_transition_flags(s)
        _add_out_flags(s)
        s.set_defaults(fn=fn)

    s = sub.add_parser("compose", help="a long motion from a timeline of segments joined by transitions")
    s.add_argument("timeline", help="timeline JSON (see README)")
    _add_out_flags(s)
    _add_search_flags(s)
    s.set_defaults(fn=_cmd_compose)

    s = sub.add_parser("evaluate", help="quality figures of a model against real test windows and baselines")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--data", required=True, help="dataset file from `dcmm prepare` (its test split is the floor)")
    s.add_argument("--out", required=True, help="folder for report.md, metrics.json and plots")
    s.add_argument("--n", type=int, default=1000, help="clips per set")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--train-subsample", type=int, default=10,
                   help="every k-th training window is the reference (dense windows overlap; 1 = all)")
    s.add_argument("--queries", type=int, default=10, help="key-pose queries per number of keys (1 and 3)")
    s.add_argument("--inbetween-windows", type=int, default=12, help="test windows per in-betweening gap")
    s.add_argument("--encoder", default=None,
                   help="motion-encoder model for the Frechet distance (default: the shipped one; trained on the "
                        "dataset when its layout differs)")
    s.add_argument("--baseline", default=None, help="Motion Manifold model for the baseline rows (default: shipped)")
    s.add_argument("--no-baseline", action="store_true", help="leave out the Motion Manifold rows")
    s.add_argument("--quick", action="store_true", help="small budgets everywhere (smoke test, not for reporting)")
    s.add_argument("--threads", type=int, default=1, help="torch threads")
    s.set_defaults(fn=_cmd_evaluate)

    s = sub.add_parser("export-onnx", help="the generator as ONNX (dynamic batch) plus its decoding spec JSON")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--out", required=True, help=".onnx file to write")
    s.set_defaults(fn=_cmd_export_onnx)

    s = sub.add_parser("demo", help="the main job end to end on the shipped model (no dataset needed)")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--out", default="out/demo", help="output folder")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.set_defaults(fn=_cmd_demo)

    s = sub.add_parser("serve", help="the interactive editor (browser page + JSON API) on a local web server")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (default: loopback only)")
    s.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    s.add_argument("--data", default=None, help="folder or .zip of BVH clips the editor may open (read in place)")
    s.add_argument("--allow-host", action="append", default=None,
                   help="a host name clients use to reach a server on the network (checked against Host); repeat")
    s.add_argument("--threads", type=int, default=1, help="torch threads (leave cores free for other work)")
    s.set_defaults(fn=_cmd_serve)

    s = sub.add_parser("blender-addon", help="write the Blender add-on (a zip to install in Blender 4.2-4.5)")
    s.add_argument("--out", default="dcmm_blender.zip", help="zip file to write (default dcmm_blender.zip)")
    s.set_defaults(fn=_cmd_blender_addon)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.fn(args)
    except DCMMError as e:  # a user error (BVHError, ModelFileError, InputError, ...): one line, no traceback
        print(f"dcmm {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file that cannot be read or written; its message names it
        print(f"dcmm {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0  # any other exception is a bug and shows its traceback


if __name__ == "__main__":
    sys.exit(main())
