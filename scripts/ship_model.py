"""Ship a trained run as the package's default model, with its model card and quality evidence.

    python scripts/ship_model.py --run runs/dcmm-bandai --data data/bandai.safetensors
    python scripts/ship_model.py --run runs/wide-d2x --model checkpoints/wide-d2x/model-70000-smooth04.safetensors \
        --prior checkpoints/wide-g/train.log --history HISTORY.md --data data/bandai.safetensors

Copies the run's EMA generator (or the snapshot ``--model``) into dcmm/pretrained/, measures the
quality figures of dcmm.evaluate (that model; the raw generator of the run's checkpoint when it is the
same step; the model it replaces; real test windows; Gaussian noise), writes MODEL_CARD.md, and copies
the training checkpoint to checkpoints/<run>/ so that a later session can --resume it. ``--prior``:
train.log files of the runs this one started from (``--init-from``), for the steps and hours in all.
"""
from __future__ import annotations

import argparse
import json
import platform
import shutil
import time
from pathlib import Path

import torch

from dcmm.checkpoint import checkpoint_step, load_checkpoint
from dcmm.data import MotionDataset
from dcmm.evaluate import format_rows, quality_report
from dcmm.generate import generate, sample_latents
from dcmm.io.files import atomic_path, atomic_write_text
from dcmm.modelfile import DEFAULT_MODEL, load_companion, load_model, save_model
from dcmm.train import build_state, checkpoint_config

ROOT = Path(__file__).resolve().parents[1]


IDLE_GAP_S = 600  # log lines further apart than this are two sittings (a resumed run): the gap is not training


def log_summary(log: Path, until: int | None = None) -> tuple[float, int]:
    """(hours of training, last step) of a train.log: the time between its lines, without the gaps
    between sittings; with ``until``, only up to that step (a snapshot shipped from a run that went on)."""
    lines = [json.loads(x) for x in log.read_text().splitlines() if x.strip()]
    lines = [x for x in lines if until is None or x["step"] <= until]
    times = [x["time"] for x in lines]
    hours = sum(d for d in (b - a for a, b in zip(times, times[1:])) if d < IDLE_GAP_S) / 3600
    return hours, int(lines[-1]["step"]) if lines else 0


def prior_summary(log: Path) -> tuple[float, int]:
    """``log_summary`` of an earlier run's train.log, with the exact step of the checkpoint beside it
    when there is one (the log's lines come every ``log_every`` steps; the run stopped in between)."""
    hours, step = log_summary(log)
    ck = log.parent / "checkpoint.safetensors"
    return hours, checkpoint_step(ck) if ck.exists() else step


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=str(ROOT / "runs/dcmm-bandai"))
    p.add_argument("--data", required=True, help="the dataset file the run was trained on")
    p.add_argument("--n", type=int, default=1000, help="samples for the quality figures")
    p.add_argument("--hardware", default=None, help="what trained it, for the card (default: this CPU)")
    p.add_argument("--model", default=None, help="the EMA snapshot to ship (default: the run's model.safetensors)")
    p.add_argument("--prior", nargs="*", default=[], help="train.log of each run this one started from")
    p.add_argument("--history", default=None, help="markdown file: the card's training history section")
    a = p.parse_args()
    torch.set_num_threads(1)
    run = Path(a.run)
    ds = MotionDataset.load(a.data)
    m = load_model(a.model or run / "model.safetensors")
    cfg = checkpoint_config(run / "checkpoint.safetensors")
    st = build_state(cfg.resolved(), ds.spec.dim, ds.config.window)
    load_checkpoint(run / "checkpoint.safetensors", st)
    st.G.eval()
    t = time.time()
    z = sample_latents(a.n, st.G.cfg.latent_dim, 0)
    extra = {}
    if st.step == m.info.get("steps"):  # the raw generator of the same step (a snapshot's is gone)
        extra["generated (raw, no EMA)"] = generate(st.G, z)
    if DEFAULT_MODEL.exists():
        previous = load_model(DEFAULT_MODEL)
        extra[f"previous default ({previous.info.get('steps')} steps)"] = generate(previous.generator, z)
    encoder = load_companion(None, "motion-encoder", ds.spec)  # the shipped evaluation encoder, if it fits
    rows = quality_report(m.net, ds, n=a.n, train_subsample=1, extra=extra, encoder=encoder)
    print(format_rows(rows), f"\n({time.time() - t:.0f} s)")

    info = dict(m.info)
    prior = [prior_summary(Path(x)) for x in a.prior]
    hours = log_summary(run / "train.log", until=int(m.info["steps"]))[0] + sum(h for h, _ in prior)
    info |= {"wall_hours": round(hours, 2), "hardware": a.hardware or cpu_name(),
             "output_smooth": float(m.net.cfg.smooth),
             "steps_total": int(m.info["steps"]) + sum(step for _, step in prior),
             "quality": rows, "licence": "CC BY-NC 4.0",
             "data": "Bandai-Namco-Research-Motiondataset-2 (Kobayashi et al. 2023, arXiv:2306.08861)"}
    save_model(DEFAULT_MODEL, "dcmm", m.net, m.spec, info)
    ck = ROOT / "checkpoints" / run.name
    ck.mkdir(parents=True, exist_ok=True)
    for name in ("checkpoint.safetensors", "train.log"):
        with atomic_path(ck / name) as tmp:
            shutil.copy(run / name, tmp)
    write_card(info, rows, ds, a.n, Path(a.history).read_text() if a.history else "")
    print(f"shipped {DEFAULT_MODEL} ({DEFAULT_MODEL.stat().st_size / 1e6:.1f} MB) at step {info['steps']}")


def cpu_name() -> str:
    try:
        line = next(x for x in Path("/proc/cpuinfo").read_text().splitlines() if x.startswith("model name"))
        return f"{line.split(':', 1)[1].strip()} CPU"
    except (OSError, StopIteration):
        return f"{platform.machine()} CPU"


def write_card(info: dict, rows: list[dict], ds: MotionDataset, n: int, history: str = "") -> None:
    tc = info["train_config"]
    s = info["data_summary"]
    card = f"""# DCMM default model: `dcmm-bandai-10fps.safetensors`

A DCMM generator (latent 50 -> 30 frames x {ds.spec.dim} pose channels at 10 fps), trained by this
project's own code (`dcmm train`) on the train split of the shared dataset. EMA weights (decay {tc['ema']}).

| fact | value |
|---|---|
| data | Bandai-Namco-Research-Motiondataset-2, 2,902 BVH clips (30 fps), 3 performers |
| split | by file, {s['files_test']} of {s['files']} files held out for test (list inside the model file, `info.data_summary.test_files`) |
| windows | dense (every 30 fps phase, source stride 1): {s['windows_train']} train / {s['windows_test']} test |
| features | {ds.spec.dim} channels (66 minus 4 never-moving twist channels), re-ordered Euler angles, paper root |
| generator steps | {info['steps_total']} in all ({info['steps']} in the last run) (paper: 1,000,000) |
| wall time | {info['wall_hours']} h |
| hardware | {info['hardware']} |
| settings | loss {tc['loss']}, batch {tc['batch']}, Adam lr {tc['lr']}{', D lr ' + str(tc['lr_d']) if tc.get('lr_d') else ''}, betas {tc['betas']}, D steps {tc['d_steps']}, fp32 (bf16 is 25x slower on this AVX2 CPU), G widths {tc['g_widths']} kernel {tc['g_kernel']}, D widths {tc['d_widths']}, minibatch std {tc['minibatch_std']}, foot-skating weight {tc.get('foot_weight', 0.0)}, IMLE weight {tc.get('imle_weight', 0.0)} (pool {tc.get('imle_pool', 256)}{', kept, ' + str(tc['imle_refresh']) + ' redrawn per update' if tc.get('imle_refresh') else ''}), output smoothing sigma {info.get('output_smooth', 0.0)} |
| licence | CC BY-NC 4.0 (inherited from the data): non-commercial use, attribution required |

Attribution: Kobayashi et al., "Motion Capture Dataset for Practical Use of AI-based Motion Editing and
Stylization", arXiv:2306.08861, 2023 (Bandai Namco Research Inc.).

## Quality evidence
Normalised feature space, whole windows (30 x {ds.spec.dim}); {len(rows)} sets of {n} clips;
nearest training window searched over all {s['windows_train']} train windows; coverage and std against a
disjoint sample of real test windows; foot sliding on 200 clips: frames in which a planted foot
(ankle or toe low and slow, `dcmm.cleanup.detect_contacts`) still moves faster than 15 cm/s, before and
after the clean-up.

{format_rows(rows)}

Reading: `FD` is the Frechet distance to real test windows in the features of the independent motion
classifier ([its card](MOTION_ENCODER_CARD.md); the real row compares two disjoint real samples);
`nn_train` of generated clips near the test windows' figure means realistic but not copied;
`nn_other` and `diversity` (mean pairwise distance) next to real data's show diversity (lower =
partial mode collapse); `std_ratio` = 1 means the per-channel spread matches real data; `coverage` is
the fraction of real windows that have a generated clip nearer than real windows' own median
nearest-neighbour distance (real: about 0.5); `accel` is the mean absolute second frame difference
(jitter), joint speed and jerk are world-space means over joints. The full suite (support test,
key-pose search, in-betweening, transitions) is `dcmm evaluate`; which training setting bought what
is measured by `benchmarks/ablation.py` (README).

Same figures for a throwaway prototype (0.7M-parameter G, 31,600 steps, EMA): nn_train 6.0 vs 2.4 for
test windows, nn_other 1.1 vs 3.7, std ratio 0.46 (raw G 0.72).
{history}
Regenerate: `python scripts/ship_model.py` with the run, snapshot and logs named in the history above
(`--run RUN --model SNAPSHOT --prior LOG... --history FILE --data data/bandai.safetensors`).
"""
    atomic_write_text(DEFAULT_MODEL.parent / "MODEL_CARD.md", card)


if __name__ == "__main__":
    main()
