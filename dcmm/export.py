"""ONNX export of the generator, for game engines and other runtimes.

The exported graph has one input and one output:
- ``z``: float32 (batch, N) latents; any norm (the graph projects them onto the sphere |z| = sqrt(N));
- ``motion``: float32 (batch, T, D) normalised pose vectors in [-1, 1].
Decoding to joint rotations (the channel layout, Euler orders, [-1, 1] scaling and root
integration) is described by the JSON written next to the .onnx file (``<name>.json``: the model's
feature spec); :func:`dcmm.features.decode_normalised` is the reference implementation.
"""
from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import torch

from dcmm.errors import InputError
from dcmm.io.files import atomic_path, atomic_write_text, check_outputs
from dcmm.modelfile import LoadedModel
from dcmm.models import ConfigSizes, ModelKind


# How an engine reads the JSON next to the graph (the test suite decodes with this text and the JSON alone).
NOTATION = {
    "motion": "output[b, t, i] is channel channels[i] at frame t (fps frames per second), in [-1, 1]",
    "scaling": "raw = (x + 1) / 2 * (spec.hi[i] - spec.lo[i]) + spec.lo[i]; radians for angles, BVH units else",
    "all_channels": "every feature channel; those not in channels are dropped and take spec.fill[k] (k in all_channels)",
    "joint_channels": "JOINT.A for each axis A of spec.orders[k] (joint spec.joints[k]): intrinsic Euler angles in "
                      "that order (scipy uppercase, e.g. 'ZXY'), the joint's local rotation",
    "root_channels": "root.vel_x, root.vel_z: displacement to the next frame in the heading frame; root.yaw_rate: "
                     "heading change to the next frame; root.height: world Y; root.tilt_x, root.tilt_z",
    "root_integration": "yaw_0 = start heading; yaw_{t+1} = yaw_t + yaw_rate_t; (x, z)_{t+1} = (x, z)_t + "
                        "(cos(yaw_t) vel_x + sin(yaw_t) vel_z, -sin(yaw_t) vel_x + cos(yaw_t) vel_z)",
    "root_rotation": "world = R_YXZ(yaw, tilt_x, tilt_z) * spec.root_ref; local = inverse(parent chain world) * world, "
                     "the parent chain (joints above spec.root) posed by spec.reference_values",
    "quaternion": "x, y, z, w (scalar last)",
    "other_joints": "joints that are neither spec.root nor in spec.joints keep spec.reference_values",
}


def spec_path(out: str | os.PathLike) -> Path:
    """The decoding spec written next to the graph ``out``: its name with suffix .json."""
    return Path(out).with_suffix(".json")


def export_onnx(model: LoadedModel, out: str | os.PathLike, opset: int = 17) -> Path:
    """Write ``out`` (.onnx, dynamic batch) and :func:`spec_path` of it (decoding spec)."""
    if model.kind is not ModelKind.DCMM:
        raise InputError(f"only DCMM generators export to ONNX (got '{model.kind}')")
    out = Path(out)
    check_outputs({"--out": out, "the decoding spec written next to it": spec_path(out)}, {})  # --out g.json: one file
    G = model.net.eval()
    example = torch.zeros(2, G.cfg.latent_dim)
    example[:, 0] = 1.0
    with atomic_path(out) as tmp, warnings.catch_warnings():
        # The tracer notes that the latent size (project_latent) and the stage lengths (G.forward) become
        # constants: they are the model's, fixed in its file; only the batch is dynamic, and the tests
        # check the graph against torch at other batch sizes. Constant folding skips strided slices.
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message="Constant folding")
        torch.onnx.export(G, (example,), str(tmp), input_names=["z"], output_names=["motion"], opset_version=opset,
                          dynamic_axes={"z": {0: "batch"}, "motion": {0: "batch"}}, dynamo=False)
        _declare_output_shape(tmp, G.cfg.frames, G.cfg.pose_dim)
    meta = {"inputs": {"z": ["batch", G.cfg.latent_dim]},
            "outputs": {"motion": ["batch", G.cfg.frames, G.cfg.pose_dim]},
            "fps": model.spec.fps, "channels": model.spec.names, "all_channels": model.spec.all_names,
            "notation": NOTATION, "spec": model.spec.to_dict()}
    atomic_write_text(spec_path(out), json.dumps(meta))
    return out


def _declare_output_shape(path: Path, frames: int, dim: int) -> None:
    """Declare ``motion`` as (batch, frames, dim): the tracer names its frame axis "batch" too, which
    tools that fix the batch (onnxruntime's make_dynamic_shape_fixed) then fix to the batch size."""
    import onnx

    graph = onnx.load(str(path))
    axes = graph.graph.output[0].type.tensor_type.shape.dim
    for axis, value in ((1, frames), (2, dim)):
        axes[axis].Clear()
        axes[axis].dim_value = value
    axes[0].Clear()
    axes[0].dim_param = "batch"
    onnx.checker.check_model(graph)
    onnx.save(graph, str(path))


def onnx_session(path: str | os.PathLike, threads: int = 1):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def run_onnx(session, z: np.ndarray) -> np.ndarray:
    return session.run(["motion"], {"z": np.asarray(z, dtype=np.float32)})[0]


class OnnxGenerator(ConfigSizes):
    """An exported generator run by onnxruntime, callable like the PyTorch one for search (a
    :class:`dcmm.models.Decoder`): latents (B, N) tensor -> clips (B, T, D) tensor. No gradients
    (CMA-ES only) and no detail code (the graph has the latent input alone)."""

    spherical = True  # the graph projects latents onto the sphere, as the generator does
    detail_shape = None

    def __init__(self, model: LoadedModel, path: str | os.PathLike | None = None, threads: int = 1):
        import tempfile

        self.cfg = model.net.cfg
        if path is None:
            self._tmp = tempfile.TemporaryDirectory()
            path = export_onnx(model, Path(self._tmp.name) / "generator.onnx")
        self.session = onnx_session(path, threads)

    def __call__(self, z: torch.Tensor, detail: torch.Tensor | None = None) -> torch.Tensor:
        if detail is not None:
            raise InputError("the onnxruntime generator has no detail code: use the PyTorch backend for it")
        if z.requires_grad:
            raise InputError("the onnxruntime generator has no gradients: use the PyTorch backend for refinement")
        return torch.from_numpy(run_onnx(self.session, z.detach().numpy()))
