"""Training checkpoints, and the weight files a run can start from (``--init-from``).

A checkpoint is one safetensors file, written atomically: the weights of G, D and the EMA generator
(prefixes ``G.``, ``D.``, ``E.``), both Adam optimisers' moments (``optG.``, ``optD.``) and the RNG
states (``rng.gen``: the run's minibatch and latent generator, ``rng.torch``), with JSON metadata
under ``dcmm_checkpoint``: the step, the run's flat TrainConfig (:meth:`dcmm.train.TrainConfig.to_dict`),
the optimisers' param groups, the loss history and the data's layout and feature spec. Loading it
into a freshly built state continues the run bit-exactly.

``--init-from`` takes a checkpoint (G, D and EMA) or a model file (:mod:`dcmm.modelfile`: G and EMA);
:func:`check_init_layout` refuses weights made for another skeleton, channels, scaling or window.
:class:`DeferredInterrupt` lets Ctrl-C save a consistent checkpoint at the next step boundary.
"""
from __future__ import annotations

import json
import os
import signal
import threading
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from dcmm.errors import InputError
from dcmm.io.files import atomic_path
from dcmm.models import ModelKind

if TYPE_CHECKING:
    from dcmm.data import MotionDataset
    from dcmm.train import State, TrainConfig

NETS = ("G", "D", "E")  # tensor prefixes of the generator, the discriminator and the EMA generator


def _flat_opt(prefix: str, opt: torch.optim.Optimizer) -> tuple[dict, dict]:
    sd = opt.state_dict()
    tensors = {f"{prefix}.{i}.{k}": v for i, s in sd["state"].items() for k, v in s.items()}
    return tensors, {"param_groups": sd["param_groups"], "keys": {str(i): list(s) for i, s in sd["state"].items()}}


def _unflat_opt(prefix: str, tensors: dict, meta: dict) -> dict:
    state = {int(i): {k: tensors[f"{prefix}.{i}.{k}"] for k in keys} for i, keys in meta["keys"].items()}
    return {"state": state, "param_groups": meta["param_groups"]}


def _nets(st: State) -> tuple:
    return st.G, st.D, st.G_ema  # in the order of NETS


def save_checkpoint(path: Path, st: State, cfg: TrainConfig, extra: dict) -> None:
    tensors = {f"{prefix}.{k}": v for prefix, net in zip(NETS, _nets(st)) for k, v in net.state_dict().items()}
    og, og_meta = _flat_opt("optG", st.opt_g)
    od, od_meta = _flat_opt("optD", st.opt_d)
    tensors |= og | od
    tensors["rng.gen"] = st.gen.get_state()
    tensors["rng.torch"] = torch.get_rng_state()
    meta = {"step": st.step, "config": cfg.to_dict(), "optG": og_meta, "optD": od_meta,
            "history": st.history, **extra}
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"dcmm_checkpoint": json.dumps(meta)})


def checkpoint_meta(path: str | os.PathLike) -> dict:
    """A checkpoint's JSON metadata (step, flat config, optimiser groups, history, layout, spec)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return json.loads(f.metadata()["dcmm_checkpoint"])
    except Exception as e:  # safetensors raises several types for damaged files
        raise InputError(f"{path}: damaged or not a DCMM training checkpoint ({e})") from e


def checkpoint_step(path: str | os.PathLike) -> int:
    """The generator step a checkpoint was written at."""
    return int(checkpoint_meta(path)["step"])


def _load_nets(st: State, t: dict) -> None:
    for prefix, net in zip(NETS, _nets(st)):
        net.load_state_dict({k[len(prefix) + 1:]: v for k, v in t.items() if k.startswith(prefix + ".")})


def load_checkpoint(path: Path, st: State) -> dict:
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads(f.metadata()["dcmm_checkpoint"])
        t = {k: f.get_tensor(k) for k in f.keys()}
    _load_nets(st, t)
    st.opt_g.load_state_dict(_unflat_opt("optG", t, meta["optG"]))
    st.opt_d.load_state_dict(_unflat_opt("optD", t, meta["optD"]))
    st.gen.set_state(t["rng.gen"])
    torch.set_rng_state(t["rng.torch"])
    st.step, st.history = meta["step"], meta["history"]
    return meta


# ---- starting from trained weights (fine-tuning) ----------------------------------------------


def read_init(path: str | os.PathLike) -> tuple[str, dict]:
    """("model", model metadata) or ("checkpoint", checkpoint metadata) of an --init-from file."""
    from dcmm.modelfile import read_metadata

    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
    except Exception as e:  # safetensors raises several types for damaged files
        raise InputError(f"--init-from {path}: not readable as a model file or training checkpoint ({e})") from e
    if "dcmm_checkpoint" in header:
        return "checkpoint", json.loads(header["dcmm_checkpoint"])
    meta = read_metadata(path)
    if meta["kind"] != ModelKind.DCMM:
        raise InputError(f"--init-from {path}: a {meta['kind']} model; fine-tuning starts from a DCMM generator")
    return "model", meta


def check_init_layout(path, kind: str, meta: dict, ds: MotionDataset) -> None:
    """Refuse weights made for another skeleton, channel layout, scaling or window length."""
    from dcmm.features import FeatureSpec, SkeletonMismatchError

    fix = f"prepare the data with `dcmm prepare ... --spec-from {path}` (its skeleton, channels and scaling)"
    spec = meta.get("spec")
    if spec is None:  # checkpoints written before they held their spec: names only
        layout = meta.get("layout", {})
        if layout.get("skeleton") != list(ds.spec.skeleton.names) or layout.get("channels") != ds.spec.names:
            raise SkeletonMismatchError(f"--init-from {path}: trained on another skeleton or channel layout than "
                                        f"this dataset ({ds.spec.dim} channels); {fix}")
    else:
        theirs = FeatureSpec.from_dict(spec)
        theirs.check_skeleton(ds.spec.skeleton, "the dataset")
        if not theirs.same_layout(ds.spec):
            raise SkeletonMismatchError(f"--init-from {path}: same skeleton, but the dataset's channels or scaling "
                                        f"differ ({ds.spec.dim} vs {theirs.dim} channels); {fix}")
    frames = meta["config"]["frames"] if kind == "model" else ds.config.window
    if frames != ds.config.window:
        raise InputError(f"--init-from {path}: the model makes {frames}-frame windows, the dataset has "
                         f"{ds.config.window}; {fix}")


def load_init(st: State, path: str | os.PathLike) -> None:
    """Weights from ``path`` into ``st``: a model file gives G and its EMA copy (D stays fresh), a
    checkpoint G, D and EMA. Optimiser moments and the step count start fresh."""
    kind, _ = read_init(path)
    with safe_open(str(path), framework="pt") as f:
        t = {k: f.get_tensor(k) for k in f.keys()}
    if kind == "model":
        st.G.load_state_dict(t)
        st.G_ema.load_state_dict(t)
        return
    _load_nets(st, t)


class DeferredInterrupt:
    """Ctrl-C or SIGTERM (kill, a service manager, a cluster's preemption) during a step takes effect after
    it: the first signal only sets ``requested`` (the loop then saves a consistent checkpoint at the step
    boundary); a second one interrupts at once, and the loop then keeps the last checkpoint instead of
    saving a half-updated state. Outside the main thread (where Python delivers no signals) it does nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested = False
        self._old: dict = {}

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = {sig: signal.signal(sig, self._handle) for sig in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False
