"""The ``dcmm`` command line. Flags live here only; every command calls the public API."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _cmd_prepare(a: argparse.Namespace) -> None:
    from dcmm.data import PrepareConfig, format_summary, prepare

    cfg = PrepareConfig(fps=a.fps, window=a.window, stride=a.stride, source_stride=a.source_stride,
                        rotation=a.rotation)
    ds = prepare(a.sources, cfg, progress=not a.quiet, workers=a.workers)
    ds.save(a.out)
    print(format_summary(ds))
    print(f"wrote {a.out}")


def _cmd_view(a: argparse.Namespace) -> None:
    from dcmm.viewer import write_viewer_page_from_files

    write_viewer_page_from_files(a.bvh, a.out)
    print(f"wrote {a.out}")


def _cmd_train(a: argparse.Namespace) -> None:
    import torch

    from dcmm.data import MotionDataset
    from dcmm.train import TrainConfig, checkpoint_config, init_distributed, train

    torch.set_num_threads(a.threads)
    init_distributed()  # no-op unless launched with torchrun
    ds = MotionDataset.load(a.data)
    if a.model == "motion-manifold":
        from dcmm.baselines import MMTrainConfig, train_motion_manifold

        mm = MMTrainConfig(seed=a.seed, ckpt_every=a.ckpt_every)
        mm.steps, mm.batch = a.steps or mm.steps, a.batch or mm.batch
        if a.dry_run:
            mm.steps, mm.ckpt_every, mm.log_every = 4, 2, 1
        train_motion_manifold(ds, a.out, mm, resume=a.resume)
        return
    if a.model == "motion-encoder":
        from dcmm.encoder import EncoderTrainConfig, train_motion_encoder

        ec = EncoderTrainConfig(seed=a.seed)
        ec.steps, ec.batch = a.steps or ec.steps, a.batch or ec.batch
        if a.dry_run:
            ec.steps, ec.log_every = 4, 1
        train_motion_encoder(ds, a.out, ec)  # minutes: no checkpoints, a rerun starts over
        print(f"model: {Path(a.out) / 'model.safetensors'}")
        return
    ckpt = Path(a.out) / "checkpoint.safetensors"
    if a.resume and ckpt.exists():
        cfg = checkpoint_config(ckpt)  # continue exactly with the settings the run started with
        if a.steps:
            cfg.steps = a.steps
    else:
        cfg = TrainConfig(loss=a.loss, steps=a.steps or 100_000, batch=a.batch or 64, lr=a.lr, seed=a.seed,
                          bf16=a.bf16, ema=a.ema, ckpt_every=a.ckpt_every, preview_every=a.preview_every,
                          r1_weight=a.r1)
    if a.dry_run:
        cfg.steps, cfg.ckpt_every, cfg.preview_every, cfg.log_every = 4, 2, 4, 1
    train(ds, a.out, cfg, resume=a.resume)
    print(f"model: {Path(a.out) / 'model.safetensors'}")


def _cmd_evaluate(a: argparse.Namespace) -> None:
    import torch

    from dcmm.data import MotionDataset
    from dcmm.evaluate import EvalConfig, format_report, run_evaluation, write_report
    from dcmm.modelfile import load_model, load_companion

    torch.set_num_threads(a.threads)
    m = load_model(a.model)
    if m.kind == "motion-encoder":
        raise ValueError(f"{a.model}: a motion encoder (evaluation features) does not generate motion")
    ds = MotionDataset.load(a.data)
    m.spec.check_layout(ds.spec, a.data)
    cfg = EvalConfig(n=a.n, seed=a.seed, train_subsample=a.train_subsample, keypose_queries=a.queries,
                     inbetween_windows=a.inbetween_windows)
    if a.quick:
        cfg.birthday_sizes, cfg.birthday_trials, cfg.keypose_max_iter, cfg.transitions = (10, 20), 4, 20, 8
        cfg.world_clips = 20
    encoder = load_companion(a.encoder, "motion-encoder", ds.spec)
    if encoder is None:
        from dcmm.encoder import EncoderTrainConfig, train_motion_encoder

        print("no motion encoder for this dataset's layout: training one on its train split")
        steps = 20 if a.quick else EncoderTrainConfig.steps
        train_motion_encoder(ds, Path(a.out) / "encoder", EncoderTrainConfig(steps=steps))
        encoder = load_model(Path(a.out) / "encoder" / "model.safetensors")
    baseline = None if a.no_baseline else load_companion(a.baseline, "motion-manifold", ds.spec)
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
    if m.kind != "dcmm":
        raise ValueError(f"{a.model}: sampling needs a DCMM generator; a {m.kind} model has no latent prior")
    z = sample_latents(a.n, m.latent_dim, a.seed)
    paths = write_clips(m.spec, generate(m.net, z), a.out, prefix="sample", latents=z.numpy(), fps=a.fps,
                        cleanup=a.cleanup)
    print(f"wrote {len(paths)} BVH clips and {Path(a.out) / 'index.html'}")


def _parse_key(spec, text: str, joints: list[str] | None):
    """``CLIP.bvh:FRAME[@TARGET]`` or a pose JSON file ``{"pose": [D values], "frame": F?, "joints": [...]?}``."""
    import numpy as np

    from dcmm.edit import Key, key_from_motion
    from dcmm.io.bvh import read_bvh

    if text.endswith(".json"):
        d = json.loads(Path(text).read_text())
        if "pose" not in d:
            raise ValueError(f"{text}: a pose JSON needs a 'pose' list of {spec.dim} normalised values")
        wanted = d.get("joints") or joints
        mask = spec.joint_mask(wanted) if wanted else None
        return Key(pose=np.asarray(d["pose"], float), mask=mask, frame=d.get("frame"), label=text)
    path, _, rest = text.rpartition(":")
    if not path:
        raise ValueError(f"key {text!r}: write CLIP.bvh:FRAME or CLIP.bvh:FRAME@TARGET_FRAME, or a pose .json")
    frame, _, target = rest.partition("@")
    try:
        frame_i, target_i = int(frame), (int(target) if target else None)
    except ValueError:
        raise ValueError(f"key {text!r}: FRAME and TARGET_FRAME must be integers") from None
    return key_from_motion(spec, read_bvh(path), frame_i, joints, target_i)


def _parse_position_key(text: str):
    """``JOINT:FRAME:X,Y,Z`` (FRAME may be ``*`` for any frame), cm in the generated clip's frame."""
    import numpy as np

    from dcmm.edit import Key

    try:
        joint, frame, xyz = text.split(":")
        pos = np.array([float(v) for v in xyz.split(",")])
        target = None if frame == "*" else int(frame)
    except ValueError:
        raise ValueError(f"--pos {text!r}: write JOINT:FRAME:X,Y,Z, e.g. Hand_R:12:30,150,20") from None
    if pos.shape != (3,):
        raise ValueError(f"--pos {text!r}: the position needs 3 values")
    return Key(pose=None, frame=target, joint=joint, position=pos, label=f"{joint}@{frame}")


def _search_config(a, G=None):
    """The chosen method's settings, with every flag the user gave on top. For a decoder without a
    detail code (the Motion Manifold baseline) the method's detail steps are off unless asked for."""
    from dcmm.edit import method_config

    given = dict(popsize=a.popsize, sigma=a.sigma, max_iter=a.max_iter, tol=a.tol, restarts=a.restarts,
                 refine_steps=a.refine, weighting=a.weighting, prior=a.prior, patience=a.patience,
                 screen=a.screen, gradient_only=a.grad_steps, diagonal=a.diagonal or None,
                 detail_steps=a.detail_steps, detail_weight=a.detail_weight, detail_accel=a.detail_accel,
                 ordered=a.ordered or None)
    if G is not None and not hasattr(G, "detail_shape") and a.detail_steps is None:
        given["detail_steps"] = 0
    return method_config(a.method, seed=a.seed, **{k: v for k, v in given.items() if v is not None})


def _cmd_keypose(a: argparse.Namespace) -> None:
    from dcmm.edit import search_keys
    from dcmm.generate import save_latent, write_motion
    from dcmm.modelfile import load_model

    m = load_model(a.model)
    keys = [_parse_key(m.spec, k, a.joints) for k in a.key or []] + [_parse_position_key(p) for p in a.pos or []]
    if not keys:
        raise ValueError("give at least one --key or --pos")
    G = m.generator
    cfg = _search_config(a, G)
    if a.backend == "onnx":
        from dcmm.export import OnnxGenerator

        if cfg.refine_steps or cfg.gradient_only or cfg.detail_steps:
            raise ValueError(f"--backend onnx has no gradients and these settings use them (method {a.method!r}, "
                             "refinement or detail steps): choose --method paper or restarts without --refine and "
                             "--detail-steps, or use --backend torch")
        G = OnnxGenerator(m)
    r = search_keys(G, m.spec, keys, cfg)
    write_motion(a.out, m.spec, r.clip, a.fps, a.cleanup)
    latent = Path(a.out).with_suffix(".latent.json")
    save_latent(latent, r.z, r.detail, error=r.error, keys=[k.label for k in keys])
    if a.json:
        print(json.dumps(r.to_json() | {"method": a.method, "bvh": str(a.out), "latent": str(latent)}))
    else:
        print(f"error {r.error:.4f} after {r.iterations} iterations ({r.seconds:.2f} s, method {a.method}); "
              f"wrote {a.out} and {latent}")
        for k, f, e, cm in zip(keys, r.key_frames, r.key_errors_deg, r.key_errors_cm):
            err = f"{cm:.1f} cm from the target" if k.pose is None else f"mean joint-angle error {e:.2f} deg"
            print(f"  key {k.label}: landed at frame {f}, {err}")


def _load_code(m, path):
    """(z, detail code or None) of a latent file, checked against the model."""
    from dcmm.generate import load_code

    shape = getattr(m.generator, "detail_shape", None)
    z, detail = load_code(path, m.latent_dim, shape)
    if detail is not None and shape is None:
        raise ValueError(f"{path}: holds a detail code, which a {m.kind} model does not have")
    return z, detail


def _load_pair(a):
    from dcmm.modelfile import load_model

    m = load_model(a.model)
    return m, _load_code(m, a.a), _load_code(m, a.b)


def _cmd_interpolate(a: argparse.Namespace) -> None:
    from dcmm.edit import interpolate, lerp_details, slerp
    from dcmm.generate import save_latent, write_motion

    if not 0.0 <= a.t <= 1.0:
        raise ValueError(f"--t must be in [0, 1], not {a.t}")
    m, (z0, d0), (z1, d1) = _load_pair(a)
    write_motion(a.out, m.spec, interpolate(m.generator, z0, z1, a.t, d0, d1), a.fps, a.cleanup)
    save_latent(Path(a.out).with_suffix(".latent.json"), slerp(z0, z1, a.t), lerp_details(m.generator, d0, d1, a.t))
    print(f"wrote {a.out}")


def _cmd_transition(a: argparse.Namespace) -> None:
    from dcmm.edit import decode
    from dcmm.generate import write_motion
    from dcmm.transition import TransitionConfig, make_transition

    m, (z0, d0), (z1, d1) = _load_pair(a)
    cfg = TransitionConfig(via=a.via, frames=a.frames, leave=a.leave, enter=a.enter, match=a.match, blend=a.blend,
                           feet=a.feet, seed=a.seed)
    tr = make_transition(m.net, m.spec, z0, z1, d0, d1, cfg)
    x = tr.motion(decode(m.net, z0, d0)[0], decode(m.net, z1, d1)[0]) if a.whole else tr.clip
    write_motion(a.out, m.spec, x, a.fps, a.cleanup)
    err = f", key error {tr.key_error_deg:.2f} deg before inertialization" if a.via == "search" else ""
    print(f"wrote {a.out}: {len(x)} frames (--via {a.via}: leaves A at frame {tr.leave}, enters B at frame "
          f"{tr.enter}{err})")


def _cmd_compose(a: argparse.Namespace) -> None:
    from dcmm.edit import Segment, compose, compose_continuous, search_keys
    from dcmm.generate import write_motion
    from dcmm.modelfile import load_model

    m = load_model(a.model)
    timeline = json.loads(Path(a.timeline).read_text())
    base = Path(a.timeline).parent
    mode = timeline.get("mode", "continuous")
    if mode not in ("continuous", "transitions"):
        raise ValueError(f"{a.timeline}: mode must be 'continuous' or 'transitions', not {mode!r}")
    segments, hold = [], []
    for i, seg in enumerate(timeline.get("segments", [])):
        if "latent" in seg:
            z, detail = _load_code(m, base / seg["latent"])
            segments.append(Segment(z=z, detail=detail))
        elif "keys" in seg:
            keys = [_parse_key(m.spec, str(base / k) if not Path(k).is_absolute() else k, seg.get("joints"))
                    for k in seg["keys"]]
            segments.append(Segment(keys=keys))
        else:
            raise ValueError(f"{a.timeline}: segment {i} needs 'latent' or 'keys'")
        hold.append(bool(seg.get("hold", False)))
    overlap = int(timeline.get("overlap", 4))
    cfg = _search_config(a, m.generator)
    if mode == "continuous" and any(hold):
        raise ValueError(f"{a.timeline}: 'hold' applies to mode 'transitions' (continuous segments always play through)")
    if mode == "continuous":
        x, seams = compose_continuous(m.generator, m.spec, segments, overlap, cfg)
        print(f"seam continuity errors: {', '.join(f'{e:.3f}' for e in seams) or 'none'}")
    else:  # transitions between segment latents: searched and inertialized, or the paper's crossfaded
        from dcmm.transition import TransitionConfig
        from dcmm.transition import compose as compose_search

        via = timeline.get("via", "search")
        if via not in ("search", "paper"):
            raise ValueError(f"{a.timeline}: via must be 'search' or 'paper', not {via!r}")
        found = [s if s.z is not None else search_keys(m.generator, m.spec, s.keys, cfg) for s in segments]
        latents, details = [f.z for f in found], [f.detail for f in found]
        if via == "paper":
            x = compose(m.generator, latents, hold, overlap=overlap, details=details)
        else:
            x, _ = compose_search(m.net, m.spec, latents, hold, details, TransitionConfig(seed=a.seed))
    write_motion(a.out, m.spec, x, a.fps, a.cleanup)
    print(f"wrote {a.out}: {len(x)} frames ({len(x) / m.spec.fps:.1f} s) from {len(segments)} segments ({mode})")


def _cmd_serve(a: argparse.Namespace) -> None:
    import ipaddress

    import torch
    import uvicorn

    from dcmm.server.app import create_app

    try:
        loopback = a.host == "localhost" or ipaddress.ip_address(a.host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        print(f"dcmm serve: warning: listening on {a.host}, reachable from other machines; the API has no "
              "authentication", file=sys.stderr)
    torch.set_num_threads(a.threads)
    app = create_app(a.model, a.data, allowed_hosts=["127.0.0.1", "localhost"] if loopback else None)
    print(f"DCMM editor: http://{a.host}:{a.port}/  (API description: /openapi.json)")
    uvicorn.run(app, host=a.host, port=a.port, log_level="warning")


def _add_search_flags(s) -> None:
    from dcmm.edit import DEFAULT_METHOD, METHODS

    s.add_argument("--seed", type=int, default=0, help="random seed (same seed, same result)")
    s.add_argument("--method", choices=sorted(METHODS), default=DEFAULT_METHOD,
                   help="search method: precise = best of 512 random latents, Adam on z from the 4 best, then Adam "
                        "on the generator's detail code (default; measured in benchmarks/keypose.py); fast = the "
                        "same without the detail code; paper = one CMA-ES run; restarts, refine, gradient. "
                        "The flags below override the method's settings")
    s.add_argument("--popsize", type=int, default=None, help="CMA-ES population (paper: 10)")
    s.add_argument("--sigma", type=float, default=None, help="CMA-ES initial step size (paper: 1.0)")
    s.add_argument("--max-iter", type=int, default=None, help="CMA-ES iteration cap (paper: 1000)")
    s.add_argument("--tol", type=float, default=None, help="stop below this objective (paper: 0.01)")
    s.add_argument("--restarts", type=int, default=None, help="batched CMA-ES runs or Adam starts; the best wins")
    s.add_argument("--refine", type=int, default=None, help="gradient refinement steps after CMA-ES")
    s.add_argument("--screen", type=int, default=None, help="random latents screened for the starts (0 = off)")
    s.add_argument("--grad-steps", type=int, default=None, help="> 0: Adam steps instead of CMA-ES")
    s.add_argument("--detail-steps", type=int, default=None,
                   help="Adam steps on the generator's stage-4 detail code after z is found (0 = off)")
    s.add_argument("--detail-weight", type=float, default=None,
                   help="weight of the detail code's mean square (default 200; larger stays closer to G(z))")
    s.add_argument("--detail-accel", type=float, default=None,
                   help="weight of the change in frame-to-frame acceleration the code may add (default 100)")
    s.add_argument("--weighting", choices=["normalised", "degrees"], default=None,
                   help="objective in the [-1, 1] feature space (paper, default) or as RMS degrees")
    s.add_argument("--prior", type=float, default=None, help="weight of (|z| - sqrt(N))^2 (default 1e-3)")
    s.add_argument("--patience", type=int, default=None,
                   help="stop when the error improved < 1%% over this many iterations (0 = paper: tol or max-iter)")
    s.add_argument("--diagonal", action="store_true", help="diagonal-covariance CMA-ES (for the 3840-dim baseline)")
    s.add_argument("--ordered", action="store_true",
                   help="keys land at increasing frames in the order given (the paper's objective: any frames)")


def _add_out_flags(s) -> None:
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--out", required=True, help="BVH file to write")
    s.add_argument("--fps", type=float, default=None, help="export frame rate (e.g. 30 or 60; slerp)")
    s.add_argument("--cleanup", action="store_true", help="remove foot sliding (contacts + two-bone leg IK)")


def _add_transition_flags(s: argparse.ArgumentParser) -> None:
    from dcmm.transition import DEFAULT_VIA, VIAS, TransitionConfig

    d = TransitionConfig()
    s.add_argument("--via", choices=VIAS, default=DEFAULT_VIA,
                   help="search (default): a searched clip continuing A and leading into B, seams inertialized; "
                        "paper: frame t of G(z(s_t)), linear s_t (paper 4.3); eased: smoothstep s_t; path: a latent "
                        "path optimised for low acceleration (benchmarks/transitions.py measures each)")
    s.add_argument("--frames", type=int, default=None, help="transition length in frames (search; default one clip)")
    s.add_argument("--leave", type=int, default=None, help="frame of A where the transition begins "
                                                            "(search default: T - match; paper: 0)")
    s.add_argument("--enter", type=int, default=None, help="frame of B where it ends (search default: match - 1; "
                                                            "paper: T - 1)")
    s.add_argument("--match", type=int, default=d.match, help="frames pinned to A and to B at each end (search)")
    s.add_argument("--blend", type=float, default=d.blend, help="frames over which each seam's offset decays "
                                                                 "(search; 0 = no inertialization)")
    s.add_argument("--feet", type=float, default=d.feet, help="weight of the foot-skating penalty on the searched "
                                                               "clip (search; 0 = none)")
    s.add_argument("--seed", type=int, default=0, help="seed of the search")
    s.add_argument("--whole", action="store_true", help="write A up to the transition, the transition and B after it")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dcmm", description="Generate and edit motion through a compact GAN latent space.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("prepare", help="BVH folders/files/zips -> one dataset file of training windows")
    s.add_argument("sources", nargs="+", help="BVH files, folders (searched recursively) or .zip archives")
    s.add_argument("--out", required=True, help="dataset file to write (.safetensors)")
    s.add_argument("--fps", type=float, default=10.0, help="target frame rate (paper: 10)")
    s.add_argument("--window", type=int, default=30, help="frames per window (paper: 30 = 3 s)")
    s.add_argument("--stride", type=int, default=10, help="window stride in target frames (paper: 10)")
    s.add_argument("--source-stride", type=int, default=None,
                   help="dense windows: stride in source frames, using every sampling phase (1 = all)")
    s.add_argument("--rotation", choices=["euler", "6d"], default="euler", help="joint rotation features")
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
    s.add_argument("--model", choices=["dcmm", "motion-manifold", "motion-encoder"], default="dcmm",
                   help="what to train: the GAN, the Motion Manifold baseline, or the evaluation's feature encoder")
    s.add_argument("--loss", choices=["sn", "wgan-gp"], default="sn",
                   help="sn: paper's loss, 1 D step per G step; wgan-gp: 5 D steps, gradient penalty")
    s.add_argument("--steps", type=int, default=None, help="generator steps (default 100000; motion-manifold: 6000 updates)")
    s.add_argument("--batch", type=int, default=None, help="minibatch size (DCMM default and paper: 64; motion-manifold: 16)")
    s.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (paper: 1e-4)")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--bf16", action="store_true", help="bf16 autocast (fast with AMX or CUDA, slow on AVX2)")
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
    s.add_argument("--n", type=int, default=8, help="number of clips")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=int, default=0, help="random seed (same seed, same clips)")
    s.add_argument("--fps", type=float, default=None, help="export frame rate (e.g. 30 or 60; slerp)")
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
    _add_out_flags(s)
    _add_search_flags(s)
    s.set_defaults(fn=_cmd_keypose)

    for name, helptext, fn in (("interpolate", "the clip of a latent between A and B (slerp)", _cmd_interpolate),
                               ("transition", "a transition clip from latent A to latent B", _cmd_transition)):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("a", help="latent file A (.latent.json from sample, keypose or the server)")
        s.add_argument("b", help="latent file B")
        if name == "interpolate":
            s.add_argument("--t", type=float, required=True, help="position between A (0) and B (1)")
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
    s.add_argument("--threads", type=int, default=1, help="torch threads (leave cores free for other work)")
    s.set_defaults(fn=_cmd_serve)
    return p


def main(argv: list[str] | None = None) -> int:
    from dcmm.features import SkeletonMismatchError
    from dcmm.io.bvh import BVHError
    from dcmm.modelfile import ModelFileError
    from dcmm.train import TrainingDiverged

    args = build_parser().parse_args(argv)
    try:
        args.fn(args)
    except (BVHError, ModelFileError, SkeletonMismatchError, TrainingDiverged, OSError, ValueError, KeyError) as e:
        print(f"dcmm {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
