"""Sampling from a trained generator and writing clips (BVH, latents, viewer page).

Latent files are JSON: ``{"z": [...], "latent_dim": N}`` so that a result can be edited later
(interpolated, used in a transition, refined). A key-pose result with detail refinement also holds
``"detail"``: its (C, T) stage-4 detail code (``dcmm.models.Generator.forward``), which the editing
commands carry along with z.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from dcmm.errors import InputError
from dcmm.features import FeatureSpec
from dcmm.io.bvh import format_bvh
from dcmm.io.files import atomic_write_text, read_small_text
from dcmm.models import project_latent


def sample_latents(n: int, latent_dim: int, seed: int) -> torch.Tensor:
    """``n`` latents from N(0, I) projected onto the model's sphere, reproducible from ``seed``."""
    gen = torch.Generator().manual_seed(int(seed))
    return project_latent(torch.randn(n, latent_dim, generator=gen))


@torch.no_grad()
def generate(G: torch.nn.Module, z: torch.Tensor) -> np.ndarray:
    """(B, T, D) normalised clips for latents (B, N)."""
    return G(torch.as_tensor(z, dtype=torch.float32)).numpy()


class LatentModelMismatch(InputError):
    """A latent file was made by another model: its numbers mean nothing in this model's space."""


def save_latent(path: str | os.PathLike, z: np.ndarray, detail: np.ndarray | None = None, model=None,
                **info) -> None:
    """Write a latent file; ``model`` (a :class:`dcmm.modelfile.LoadedModel`) records its identity."""
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    if detail is not None:
        info["detail"] = np.round(np.asarray(detail, dtype=np.float64), 7).tolist()
    if model is not None:
        info["model"] = model.identity
    atomic_write_text(path, json.dumps({"z": z.tolist(), "latent_dim": len(z), **info}, indent=1))


def load_code(path: str | os.PathLike, latent_dim: int | None = None,
              detail_shape: tuple[int, int] | None = None, model=None) -> tuple[np.ndarray, np.ndarray | None]:
    """(z, detail code or None) from a latent file, checked against the model's sizes and, when the
    file names the model that made it and ``model`` is given, against that model's identity."""
    try:
        d = json.loads(read_small_text(path, "latent"))
        if not isinstance(d, dict) or "z" not in d:
            raise ValueError('it has no "z" field, the latent')
        z = np.asarray(d["z"], dtype=np.float64)
        detail = None if d.get("detail") is None else np.asarray(d["detail"], dtype=np.float64)
        made_by = d.get("model")
        made_id = None if made_by is None else str(made_by["id"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError, OverflowError, RecursionError) as e:
        raise InputError(f"{path}: not a DCMM latent file ({e}); write one with `dcmm sample` or `dcmm keypose`") from e
    if model is not None and made_id is not None and made_id != model.identity["id"]:
        steps = made_by.get("steps") if isinstance(made_by, dict) else None
        raise LatentModelMismatch(
            f"{path}: made by another model (id {made_id}{f', {steps} training steps' if steps else ''}), not by "
            f"this one (id {model.identity['id']}): a latent means nothing in another model's space. Pass --model "
            "with the model that made it, or make the motion again with this model (dcmm keypose on its BVH's "
            "frames finds this model's nearest latent)")
    if z.ndim != 1 or not np.all(np.isfinite(z)):
        raise InputError(f"{path}: the latent must be a list of finite numbers")
    with np.errstate(over="ignore"):  # the generator projects z onto its sphere: only the direction counts
        norm = float(np.linalg.norm(z))
    if not np.isfinite(norm) or norm == 0:
        raise InputError(f"{path}: the latent's length is {norm:g}; a latent needs a direction (a finite, "
                         "non-zero length)")
    if detail is not None and not np.all(np.isfinite(detail)):
        raise InputError(f"{path}: the detail code must hold finite numbers")
    if latent_dim is not None and z.shape != (latent_dim,):
        raise InputError(f"{path}: latent has {z.size} values but the model's latent space has {latent_dim}")
    if detail is not None and detail_shape is not None and detail.shape != tuple(detail_shape):
        raise InputError(f"{path}: detail code has shape {detail.shape} but the model's is {tuple(detail_shape)}")
    return z, detail


def load_latent(path: str | os.PathLike, latent_dim: int | None = None) -> np.ndarray:
    """The latent z of a latent file (without its detail code)."""
    return load_code(path, latent_dim)[0]


def clip_to_local(spec: FeatureSpec, x: np.ndarray, fps: float | None = None, start=(0.0, 0.0, 0.0),
                  cleanup: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Decode a normalised clip (T, D) to local poses, optionally with foot-contact clean-up
    (:mod:`dcmm.cleanup`, at the model's frame rate) and resampled to ``fps`` (slerp): (lrot, lpos, fps)."""
    from dcmm.features import decode_normalised
    from dcmm.kinematics import resample_local

    lrot, lpos = decode_normalised(spec, x, start)
    if cleanup:
        from dcmm.cleanup import clean_foot_contacts

        lrot, lpos = clean_foot_contacts(spec.skeleton, lrot, lpos, spec.fps)
    out_fps = fps or spec.fps
    if out_fps != spec.fps:
        lrot, lpos = resample_local(lrot, lpos, spec.fps, out_fps)
    return lrot, lpos, out_fps


def local_to_motion(spec: FeatureSpec, lrot: np.ndarray, lpos: np.ndarray, fps: float, source: str = "<generated>"):
    """A BVH motion of the model's skeleton from local poses at ``fps``."""
    from dcmm.kinematics import motion_from_local

    return motion_from_local(spec.skeleton, lrot, lpos, fps, source)


def clip_to_motion(spec: FeatureSpec, x: np.ndarray, fps: float | None = None, start=(0.0, 0.0, 0.0),
                   source: str = "<generated>", cleanup: bool = False):
    """Decode a normalised clip (T, D) to a BVH motion, optionally with foot-contact clean-up
    (:mod:`dcmm.cleanup`, at the model's frame rate) and resampled to ``fps`` (slerp)."""
    lrot, lpos, out_fps = clip_to_local(spec, x, fps, start, cleanup)
    return local_to_motion(spec, lrot, lpos, out_fps, source)


def write_motion(path: str | os.PathLike, spec: FeatureSpec, x: np.ndarray, fps: float | None = None,
                 cleanup: bool = False, rotations_only: bool = False) -> str:
    """Write a normalised clip as BVH; returns the BVH text. ``rotations_only``: position channels on the
    moving root only (:func:`dcmm.io.bvhwrite.root_positions_only`, the layout three.js reads right)."""
    text = format_bvh(clip_to_motion(spec, x, fps, cleanup=cleanup), rotations_only)
    atomic_write_text(path, text)
    return text


PAGE_CLIPS = 64  # clips one viewer page plays side by side (500 made a 22 MB page; 10,000 at 240 fps, 9 GB)


def write_clips(spec: FeatureSpec, clips: np.ndarray, out_dir: str | os.PathLike, prefix: str = "clip",
                latents: np.ndarray | None = None, page: bool = True, fps: float | None = None,
                cleanup: bool = False, model=None, rotations_only: bool = False) -> list[Path]:
    """Decode normalised clips ``(B, T, D)`` to BVH files in ``out_dir`` (+ latents, + viewer page).

    Everything is written to a temporary folder first and moved in only when all of it succeeded,
    replacing an earlier run's ``prefix_*`` files and page: a failure midway leaves ``out_dir`` as it
    was, never a mix of two runs."""
    import tempfile

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names, texts = [], []
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".writing-") as tmp:
        tmp = Path(tmp)
        for i, x in enumerate(clips):
            stem = f"{prefix}_{i:03d}"
            text = write_motion(tmp / f"{stem}.bvh", spec, x, fps, cleanup, rotations_only)
            names.append(f"{stem}.bvh")
            if len(texts) < PAGE_CLIPS:  # the page plays the first ones; every clip is a file
                texts.append((stem, text))
            if latents is not None:
                save_latent(tmp / f"{stem}.latent.json", latents[i], model=model)
                names.append(f"{stem}.latent.json")
        if page:
            from dcmm.viewer import write_viewer_page

            more = f" (the first {len(texts)} of {len(clips)})" if len(clips) > len(texts) else ""
            write_viewer_page(texts, tmp / "index.html", title=f"DCMM - {out_dir.name}{more}")
            names.append("index.html")
        for old in out_dir.glob(f"{prefix}_*"):  # an earlier run's clips that this run does not replace
            if old.name not in names and old.suffix in (".bvh", ".json"):
                old.unlink()
        for name in names:
            os.replace(tmp / name, out_dir / name)  # same file system: each move is atomic
    return [out_dir / n for n in names if n.endswith(".bvh")]
