"""Self-describing model files: safetensors for tensors, JSON (in the safetensors header) for the
network config, the skeleton, the channel layout and the scaling. No pickle anywhere.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from dcmm.errors import DCMMError, InputError
from dcmm.features import FeatureSpec
from dcmm.io.files import atomic_path
from dcmm.models import (Decoder, Generator, GeneratorConfig, ManifoldDecoder, ModelKind, MotionEncoder,
                         MotionEncoderConfig, MotionManifold, MotionManifoldConfig, config_from_dict, config_to_dict)

FORMAT = "dcmm-model/1"
PRETRAINED_DIR = Path(__file__).parent / "pretrained"
DEFAULT_MODEL = PRETRAINED_DIR / "dcmm-bandai-10fps.safetensors"
DEFAULT_BASELINE = PRETRAINED_DIR / "motion-manifold-bandai-10fps.safetensors"  # Holden et al. 2016, our training
DEFAULT_ENCODER = PRETRAINED_DIR / "motion-encoder-bandai-10fps.safetensors"  # evaluation features


class ModelFileError(DCMMError, ValueError):
    """A model file is missing, damaged, or not a DCMM model."""


@dataclass
class LoadedModel:
    kind: ModelKind  # the generator, the Motion Manifold baseline or the evaluation's motion encoder
    net: torch.nn.Module
    spec: FeatureSpec
    info: dict = field(default_factory=dict)  # training facts: steps, data, settings

    def __post_init__(self):
        self.kind = ModelKind(self.kind)  # a kind given by its stored name ("dcmm") works too

    @property
    def generator(self) -> Decoder:
        """latent (B, N) -> clip (B, T, D): the DCMM generator, or the baseline's decoder."""
        if self.kind is ModelKind.MOTION_ENCODER:
            raise ModelFileError("this model file is a motion encoder (evaluation features), not a generator")
        return self.net if self.kind is ModelKind.DCMM else ManifoldDecoder(self.net)

    @cached_property
    def identity(self) -> dict:
        """What latent files record of the model that made them: ``id`` (a hash of the weights, the
        architecture and the feature spec: two models share it only when they decode every latent alike),
        the kind, the architecture and the training steps."""
        h = hashlib.sha256(json.dumps({"kind": self.kind.value, "config": config_to_dict(self.net.cfg),
                                       "spec": self.spec.to_dict()}, sort_keys=True).encode())
        for name, t in sorted(self.net.state_dict().items()):
            h.update(name.encode())
            h.update(t.detach().float().contiguous().cpu().numpy().tobytes())
        return {"id": h.hexdigest()[:16], "kind": self.kind.value, "config": config_to_dict(self.net.cfg),
                "steps": self.info.get("steps")}

    @property
    def latent_dim(self) -> int:
        return self.net.cfg.latent_dim if self.kind is ModelKind.DCMM else int(torch.tensor(self.net.code_shape).prod())


def save_model(path: str | os.PathLike, kind: ModelKind | str, net: torch.nn.Module, spec: FeatureSpec,
               info: dict) -> None:
    meta = {"format": FORMAT, "kind": ModelKind(kind).value, "config": config_to_dict(net.cfg), "spec": spec.to_dict(), "info": info}
    tensors = {k: v.detach().float().contiguous().cpu() for k, v in net.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"dcmm": json.dumps(meta)})


def read_metadata(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not path.exists():
        raise ModelFileError(f"model file not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise ModelFileError(f"{path}: damaged or not a safetensors model file ({e})") from e
    if "dcmm" not in header:
        raise ModelFileError(f"{path}: a safetensors file but not a DCMM model (no 'dcmm' metadata)")
    meta = json.loads(header["dcmm"])
    if meta.get("format") != FORMAT:
        raise ModelFileError(f"{path}: model format {meta.get('format')!r}, this DCMM reads {FORMAT!r}")
    return meta


NETWORKS = {ModelKind.DCMM: (Generator, GeneratorConfig),  # what each kind of file holds
            ModelKind.MOTION_MANIFOLD: (MotionManifold, MotionManifoldConfig),
            ModelKind.MOTION_ENCODER: (MotionEncoder, MotionEncoderConfig)}


def load_model(path: str | os.PathLike | None = None) -> LoadedModel:
    """Load a model file (default: the shipped pretrained model)."""
    path = Path(path) if path else DEFAULT_MODEL
    meta = read_metadata(path)
    try:
        kind = ModelKind(meta["kind"])
    except ValueError:
        raise ModelFileError(f"{path}: unknown model kind {meta['kind']!r}") from None
    network, config = NETWORKS[kind]
    try:
        net = network(config_from_dict(config, meta["config"]))
    except InputError as e:  # a stored setting out of range
        raise ModelFileError(f"{path}: {e}") from None
    try:
        with safe_open(str(path), framework="pt") as f:
            state = {k: f.get_tensor(k) for k in f.keys()}
        net.load_state_dict(state)
    except (SafetensorError, RuntimeError, OSError) as e:
        raise ModelFileError(f"{path}: weights do not match the stored config ({e})") from e
    bad = next((k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()), None)
    if bad is not None:  # a diverged run's weights (--ema nan): every clip would be NaN
        raise ModelFileError(f"{path}: weight {bad} holds NaN or infinity: the run that wrote it diverged")
    net.eval()
    return LoadedModel(kind=kind, net=net, spec=FeatureSpec.from_dict(meta["spec"]), info=meta["info"])


def load_companion(path: str | os.PathLike | None, kind: ModelKind | str, spec: FeatureSpec) -> LoadedModel | None:
    """A model of ``kind`` for data with ``spec``: the given file (which must match: else an error),
    or the shipped one of that kind when it matches ``spec``'s layout (else None)."""
    kind = ModelKind(kind)
    if path is not None:
        m = load_model(path)
        if m.kind is not kind:
            raise ModelFileError(f"{path}: a {m.kind} model, not a {kind} model")
        m.spec.check_layout(spec, f"{path}")
        return m
    default = {ModelKind.MOTION_MANIFOLD: DEFAULT_BASELINE, ModelKind.MOTION_ENCODER: DEFAULT_ENCODER}[kind]
    if not default.exists():
        return None
    m = load_model(default)
    return m if m.spec.same_layout(spec) else None
