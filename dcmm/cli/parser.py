"""The ``dcmm`` command line's flags: one builder per command. Flags live here only; every default a
setting has elsewhere (the training configs, the search options, the transition config) is read
from there, not restated.
"""
from __future__ import annotations

import argparse

from dcmm.baselines import MMTrainConfig
from dcmm.cli import commands
from dcmm.cli.args import (MAX_BATCH, MAX_FADE_SECONDS, MAX_FILTER_FRAMES, MAX_SAMPLES, MAX_THREADS, MAX_WIDTH, MAX_WINDOW,
                           _at_least, _bounded, _count, _decay, _device, _export_fps, _finite, _non_negative, _odd, _positive)
from dcmm.data import PrepareConfig
from dcmm.evaluate import EvalConfig
from dcmm.interpolation import FinishConfig
from dcmm.models import DiscriminatorConfig, GeneratorConfig, ModelKind
from dcmm.search.config import DEFAULT_METHOD, METHOD_HELP, METHODS, SEED_MAX, search_options
from dcmm.train import FINETUNE_LR, FINETUNE_STEPS, TrainConfig
from dcmm.transition import DEFAULT_VIA, VIAS, TransitionConfig

SEARCH_THREADS = "every search runs at this count; 1 measured fastest"
_SEED = _count(0, SEED_MAX)  # numpy's seeds are unsigned 32-bit integers


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dcmm", description="Generate and edit motion through a compact GAN latent space.")
    p.set_defaults(threads=None)  # commands without --threads leave torch's thread count as it is
    sub = p.add_subparsers(dest="command", required=True)
    for add in (_add_prepare, _add_view, _add_mirror, _add_train, _add_sample, _add_keypose, _add_latent_pair,
                _add_compose, _add_evaluate, _add_export_onnx, _add_demo, _add_serve, _add_blender_addon):  # --help order
        add(sub)
    return p


def _words(values) -> str:
    return " ".join(map(str, values))


def _rate(lr: float) -> str:
    return f"{lr:.0e}".replace("e-0", "e-")  # 1e-4, as the paper writes it


def _add_threads_flag(s, why: str = "") -> None:
    """--threads: torch's thread count for the whole command, set once (dcmm.cli.main)."""
    s.add_argument("--threads", type=_count(1, MAX_THREADS), default=1, help="torch threads" + (f" ({why})" if why else ""))


def _add_prepare(sub) -> None:
    d = PrepareConfig()
    s = sub.add_parser("prepare", help="BVH folders/files/zips -> one dataset file of training windows")
    s.add_argument("sources", nargs="+", help="BVH files, folders (searched recursively) or .zip archives")
    s.add_argument("--out", required=True, help="dataset file to write (.safetensors)")
    s.add_argument("--fps", type=_positive, default=None, help=f"target frame rate (default and paper: {d.fps:g})")
    s.add_argument("--window", type=_count(2, MAX_WINDOW), default=None,
                   help=f"frames per window (default and paper: {d.window} = {d.window / d.fps:g} s)")
    s.add_argument("--stride", type=_count(1), default=None, help=f"window stride in target frames (paper: 10; default "
                   f"{d.stride}, or dense windows below {d.dense_below:,} windows)")
    s.add_argument("--source-stride", type=_count(1), default=None,
                   help="dense windows: stride in source frames, using every sampling phase (1 = all)")
    s.add_argument("--rotation", choices=["euler", "6d"], default=None,
                   help=f"joint rotation features (default {d.rotation})")
    s.add_argument("--split", choices=["auto", "files", "time", "none"], default=d.split,
                   help="test split: whole files, the end of each take, or none (auto: files from 20 files up, else time)")
    s.add_argument("--spec-from", default=None,
                   help="encode with this model's feature spec (Euler orders, channels, scaling, fps, window): "
                        "data for `dcmm train --init-from` the same model")
    s.add_argument("--mirror", action="store_true",
                   help="also train on each training take's left-right mirror image (twice the training "
                        "motion; the test split stays real, unmirrored motion)")
    s.add_argument("--workers", type=_count(1, MAX_THREADS), default=None, help="processes (default: all cores)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(fn=commands.cmd_prepare)


def _add_view(sub) -> None:
    s = sub.add_parser("view", help="write a self-contained HTML page that plays BVH clips side by side")
    s.add_argument("bvh", nargs="+", help="BVH files")
    s.add_argument("--out", required=True, help="HTML page to write")
    s.set_defaults(fn=commands.cmd_view)


def _add_mirror(sub) -> None:
    s = sub.add_parser("mirror", help="a BVH take performed by its left-right mirror image (same skeleton and channels)")
    s.add_argument("bvh", help="BVH file (its joints paired by name: Hand_L/Hand_R, LeftArm/RightArm, l_hip/r_hip)")
    s.add_argument("--out", required=True, help="BVH file to write")
    s.set_defaults(fn=commands.cmd_mirror)


def _add_train(sub) -> None:
    d, mm, g, dc = TrainConfig(), MMTrainConfig(), GeneratorConfig(), DiscriminatorConfig()
    s = sub.add_parser("train", help="train a DCMM GAN (or the Motion Manifold baseline) on a prepared dataset")
    s.add_argument("--data", required=True, help="dataset file from `dcmm prepare`")
    s.add_argument("--out", required=True, help="run folder (checkpoint, model, log, previews)")
    s.add_argument("--model", choices=[k.value for k in ModelKind], default=ModelKind.DCMM.value,
                   help="what to train: the GAN, the Motion Manifold baseline, or the evaluation's feature encoder")
    s.add_argument("--loss", choices=["sn", "wgan-gp"], default=None,
                   help=f"sn: paper's loss, 1 D step per G step; wgan-gp: 5 D steps, gradient penalty (default {d.loss}; "
                        "with --resume: the run's own, another is refused, as for --batch, --seed, --ema, --r1)")
    s.add_argument("--steps", type=_count(1), default=None, help=f"generator steps (default {d.steps}; {FINETUNE_STEPS} with "
                   f"--init-from; motion-manifold: {mm.steps} updates)")
    s.add_argument("--batch", type=_count(1, MAX_BATCH), default=None,
                   help=f"minibatch size (DCMM default and paper: {d.batch}; motion-manifold: {mm.batch})")
    s.add_argument("--lr", type=_positive, default=None,
                   help=f"Adam learning rate (paper and default: {_rate(d.lr)}; {_rate(FINETUNE_LR)} with --init-from; "
                        "with --resume: the run continues at this rate, a step decay)")
    s.add_argument("--lr-d", type=_positive, default=None,
                   help="the discriminator's learning rate (default: --lr's, as in the paper; two time-scale "
                        "updates, Heusel et al. 2017: a higher one; with --resume: from here on)")
    s.add_argument("--init-from", default=None,
                   help="start from a model file (G and EMA, fresh D) or a checkpoint (G, D, EMA); data prepared "
                        f"with `dcmm prepare --spec-from` it. Defaults then: {FINETUNE_STEPS} steps, "
                        f"lr {_rate(FINETUNE_LR)}")
    s.add_argument("--seed", type=_SEED, default=None, help=f"random seed (default {d.seed})")
    s.add_argument("--bf16", action="store_true", help="bf16 autocast (fast with AMX or CUDA, slow on AVX2); "
                   "never switched on by the machine, and a resumed run keeps its precision")
    s.add_argument("--device", type=_device, default="cpu", help="cpu, cuda, cuda:N or auto (CUDA when available); "
                   "a checkpoint resumes on any device")
    s.add_argument("--g-widths", type=_count(1, MAX_WIDTH), nargs=len(g.widths), default=None, metavar="W",
                   help=f"generator stage widths (default {_words(g.widths)}; the wide model: 256 256 128 128 64)")
    s.add_argument("--g-kernel", type=_odd, default=None, help=f"generator temporal kernel (default {g.kernel}; wide: 5)")
    s.add_argument("--d-widths", type=_count(1, MAX_WIDTH), nargs="+", default=None, metavar="W",
                   help=f"discriminator stage widths (default {_words(dc.widths)})")
    s.add_argument("--mbstd-group", type=_count(0), default=None, metavar="N",
                   help="clips per minibatch-std group of the discriminator (default 0: the whole batch; "
                        "Karras et al. 2020: 4); it changes no weight, so with --resume: from here on")
    s.add_argument("--ema", type=_decay, default=None, help=f"EMA decay of generator weights, 0 to < 1 (0 = off; "
                   f"default {d.ema:g})")
    s.add_argument("--r1", type=_non_negative, default=None, help=f"R1 penalty weight (0 = off; default {d.r1_weight:g})")
    s.add_argument("--foot-weight", type=_non_negative, default=None,
                   help=f"weight of the foot-skating penalty on generated clips (default {d.foot_weight:g}: off, as "
                        "in the paper; with --resume: from here on)")
    s.add_argument("--diversity-weight", type=_non_negative, default=None,
                   help=f"weight of the mode-seeking term (Mao et al. 2019) that pulls near-duplicate clips apart "
                        f"(default {d.diversity_weight:g}: off, as in the paper; with --resume: from here on)")
    s.add_argument("--imle-weight", type=_non_negative, default=None,
                   help=f"weight of the nearest-sample pull (IMLE, Li & Malik 2018): each real window draws its nearest "
                        f"generated clip toward it, against mode dropping (default {d.imle_weight:g}: off, as in the "
                        "paper; with --resume: from here on)")
    s.add_argument("--imle-pool", type=_count(1), default=None, metavar="N",
                   help=f"latents searched per update for those nearest clips (default {d.imle_pool}; with --resume: "
                        "from here on)")
    s.add_argument("--imle-refresh", type=_count(0), default=None, metavar="N",
                   help="of the pool, latents drawn afresh and rendered per update; the rest are kept from earlier "
                        "updates, so a large pool costs what N cost (default 0: all, a fresh pool each update; with "
                        "--resume: from here on)")
    s.add_argument("--ckpt-every", type=_count(1), default=None,
                   help=f"steps between checkpoints (default {d.ckpt_every}; with --resume: from here on)")
    s.add_argument("--preview-every", type=_count(0), default=None,
                   help=f"steps between previews (0 = off; default {d.preview_every}; with --resume: from here on)")
    _add_threads_flag(s, "leave a core free for other work")
    s.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.safetensors")
    s.add_argument("--dry-run", action="store_true",
                   help=f"{commands.DRY_RUN_STEPS} steps with checkpoints and a preview (smoke test)")
    s.set_defaults(fn=commands.cmd_train)


def _add_sample(sub) -> None:
    s = sub.add_parser("sample", help="write N generated clips (BVH + latents) and a viewer page")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--n", type=_count(1, MAX_SAMPLES), default=8, help=f"number of clips (at most {MAX_SAMPLES:,})")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=_SEED, default=0, help="random seed (same seed, same clips)")
    s.add_argument("--fps", type=_export_fps, default=None, help="export frame rate, 1-240 (e.g. 30 or 60; slerp)")
    s.add_argument("--cleanup", action="store_true", help="remove foot sliding (contacts + two-bone leg IK)")
    _add_rotations_only(s)
    s.set_defaults(fn=commands.cmd_sample)


def _add_keypose(sub) -> None:
    s = sub.add_parser("keypose", help="generate a clip that contains the given key poses (a latent search: "
                                       "Adam by default, or the paper's CMA-ES)")
    s.add_argument("--key", action="append", default=None,
                   help="CLIP.bvh:FRAME (any frame), CLIP.bvh:FRAME@TARGET (timed) or a pose .json; repeat")
    s.add_argument("--pos", action="append", default=None,
                   help="joint-position key JOINT:FRAME:X,Y,Z in cm (FRAME '*' = any), clip frame; repeat")
    s.add_argument("--joints", nargs="+", default=None, help="partial keys: only these joints count ('root' too)")
    s.add_argument("--backend", choices=["torch", "onnx"], default="torch",
                   help="run the generator in PyTorch or onnxruntime during the search (see benchmarks/inference.py)")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    _add_exact_flags(s)
    _add_out_flags(s)
    _add_search_flags(s)
    _add_threads_flag(s, SEARCH_THREADS)
    s.set_defaults(fn=commands.cmd_keypose)


def _add_exact_flags(s) -> None:
    s.add_argument("--no-exact", action="store_true",
                   help="write the generator's result as it is (default: warped so that every key holds exactly)")
    s.add_argument("--warp-fade", type=_bounded(0, MAX_FADE_SECONDS), default=1.0,
                   help="seconds over which the exact-key warp fades out beyond the first and last key")


def _add_latent_pair(sub) -> None:
    for name, helptext, fn in (
            ("interpolate", "the clip of a latent between A and B (slerp)", commands.cmd_interpolate),
            ("transition", "a transition clip from latent A to latent B", commands.cmd_transition)):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("a", help="latent file A (.latent.json from sample, keypose or the server)")
        s.add_argument("b", help="latent file B")
        if name == "interpolate":
            s.add_argument("--t", type=_finite, required=True, help="position between A (0) and B (1)")
            _add_finish_flags(s)
        else:
            _add_transition_flags(s)
            _add_threads_flag(s, SEARCH_THREADS)
        _add_out_flags(s)
        s.set_defaults(fn=fn)


def _add_compose(sub) -> None:
    s = sub.add_parser("compose", help="a long motion from a timeline of segments joined by transitions")
    s.add_argument("timeline", help="timeline JSON (see README)")
    _add_exact_flags(s)  # the keys of key segments (continuous mode)
    _add_out_flags(s)
    _add_search_flags(s)
    _add_threads_flag(s, SEARCH_THREADS)
    s.set_defaults(fn=commands.cmd_compose)


def _add_evaluate(sub) -> None:
    s = sub.add_parser("evaluate", help="quality figures of a model against real test windows and baselines")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--data", required=True, help="dataset file from `dcmm prepare` (its test split is the floor)")
    s.add_argument("--out", required=True, help="folder for report.md, metrics.json and plots")
    s.add_argument("--n", type=_count(4, MAX_SAMPLES), default=1000, help="clips per set")
    s.add_argument("--seed", type=_SEED, default=0, help="random seed")
    s.add_argument("--train-subsample", type=_count(1), default=10,
                   help="every k-th training window is the reference (dense windows overlap; 1 = all)")
    s.add_argument("--queries", type=_count(1, 1000), default=10, help="key-pose queries per number of keys (1 and 3)")
    s.add_argument("--inbetween-windows", type=_count(1, MAX_SAMPLES), default=EvalConfig.inbetween_windows,
                   help="test windows per in-betweening gap")
    s.add_argument("--encoder", default=None,
                   help="motion-encoder model for the Frechet distance (default: the shipped one; trained on the "
                        "dataset when its layout differs)")
    s.add_argument("--baseline", default=None, help="Motion Manifold model for the baseline rows (default: shipped)")
    s.add_argument("--no-baseline", action="store_true", help="leave out the Motion Manifold rows")
    s.add_argument("--quick", action="store_true", help="small budgets everywhere (smoke test, not for reporting)")
    _add_threads_flag(s)
    s.set_defaults(fn=commands.cmd_evaluate)


def _add_export_onnx(sub) -> None:
    s = sub.add_parser("export-onnx", help="the generator as ONNX (dynamic batch) plus its decoding spec JSON")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--out", required=True, help=".onnx file to write")
    s.set_defaults(fn=commands.cmd_export_onnx)


def _add_demo(sub) -> None:
    s = sub.add_parser("demo", help="the main job end to end on the shipped model (no dataset needed)")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--out", default="out/demo", help="output folder")
    s.add_argument("--seed", type=_SEED, default=0, help="random seed")
    _add_threads_flag(s, SEARCH_THREADS)
    s.set_defaults(fn=commands.cmd_demo)


def _add_serve(sub) -> None:
    s = sub.add_parser("serve", help="the interactive editor (browser page + JSON API) on a local web server")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (default: loopback only)")
    s.add_argument("--port", type=_count(0, 65535), default=8000, help="port (default 8000)")
    s.add_argument("--data", default=None, help="folder or .zip of BVH clips the editor may open (read in place)")
    s.add_argument("--allow-host", action="append", default=None,
                   help="a host name clients use to reach a server on the network (checked against Host); repeat")
    _add_threads_flag(s, "leave cores free for other work; every search runs at this count")
    s.set_defaults(fn=commands.cmd_serve)


def _add_blender_addon(sub) -> None:
    s = sub.add_parser("blender-addon", help="write the Blender add-on (a zip to install in Blender 4.2-4.5)")
    s.add_argument("--out", default="dcmm_blender.zip", help="zip file to write (default dcmm_blender.zip)")
    s.set_defaults(fn=commands.cmd_blender_addon)


def _add_search_flags(s) -> None:
    """--method, then one flag per search option, each derived from its one declaration in
    :mod:`dcmm.search.config` (name, help, smallest value; older spellings kept as aliases)."""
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
    """The argument type of a numeric search option: its smallest value checked, like every CLI number, and
    its CLI bound where it sizes a batch in memory."""
    o = spec.option
    if spec.type is int:
        return int if o.low is None else _count(int(o.low), None if o.cli_most is None else int(o.cli_most))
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
    _add_rotations_only(s)


def _add_rotations_only(s) -> None:
    s.add_argument("--rotations-only", action="store_true",
                   help="position channels on the moving root only, every other joint's translation in its OFFSET "
                        "(three.js's BVHLoader adds OFFSET to position channels: the model's layout doubles its bones)")



def _add_finish_flags(s: argparse.ArgumentParser) -> None:
    d = FinishConfig()
    s.add_argument("--edge", type=_count(0), default=d.edge, help="frames at each end of the generated clip replaced "
                                                              "by extrapolation (its jerkiest; 0 = play them)")
    s.add_argument("--smooth", type=_bounded(0, MAX_FILTER_FRAMES), default=d.smooth,
                   help="std in frames of the low-pass on the clip (0 = none)")
    s.add_argument("--free-feet", action="store_true", help="do not pin planted feet (they slide as generated)")


def _add_transition_flags(s: argparse.ArgumentParser) -> None:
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
                                                                 "(search; 0 = no inertialization; at most the transition's length - 1)")
    s.add_argument("--feet", type=_non_negative, default=d.feet, help="weight of the foot-skating penalty on the searched "
                                                               "clip (search; 0 = none)")
    s.add_argument("--edge", type=_count(0), default=d.edge, help="frames at each end of a generated clip not played "
                                                              "as generated (search; its jerkiest; 0 = play them)")
    s.add_argument("--smooth", type=_bounded(0, MAX_FILTER_FRAMES), default=d.smooth,
                   help="std in frames of the low-pass on the searched clip (search; 0 = none)")
    s.add_argument("--free-feet", action="store_true", help="do not pin planted feet through the transition (search)")
    s.add_argument("--seed", type=_SEED, default=0, help="seed of the search")
    s.add_argument("--whole", action="store_true", help="write A up to the transition, the transition and B after it")
