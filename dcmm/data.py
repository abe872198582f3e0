"""Dataset preparation: BVH sources -> one file of normalised feature sequences and windows.

Storage (safetensors; metadata JSON under the key ``dcmm_dataset``):
- ``frames`` (N, D) float32: normalised pose vectors of every sequence, concatenated. A sequence
  is one source file at the target fps and one sampling phase (30 fps -> 10 fps has phases 0, 1, 2);
- ``seq_start``, ``seq_len``, ``seq_file``, ``seq_phase`` (S,) int64: where each sequence lies;
- ``win_seq``, ``win_offset``, ``win_source_frame`` (W,) int64: window w is frames
  ``seq_start[win_seq[w]] + win_offset[w] + arange(window)``, and starts at ``win_source_frame[w]``
  of its source file (counted at the file's own frame rate);
- ``file_test`` (F,) bool: the train/test split, by file.
Windows are cut on the fly (:meth:`MotionDataset.windows`), so dense windows cost no extra storage.

Train/test split (stable: a function of file names and skeletons only): files are grouped by
(content, style, performer), where content and style come from ``{prefix}_{content}_{style}_{id}``
names and the performer is the skeleton's bone-offset signature; inside each group files are
ordered by the SHA-1 of their base name and every 10th (ranks 0, 10, 20, ... counted across the
concatenated groups) goes to test. This gives ~10 % test, spread over contents, styles and
performers.
"""
from __future__ import annotations

import functools
import hashlib
import multiprocessing as mp
import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file
from tqdm import tqdm

from dcmm.errors import DCMMError, InputError
from dcmm.features import FeatureSpec, encode, fit_spec
from dcmm.io.bvh import BVHError, Motion, parse_bvh
from dcmm.io.files import atomic_path, iter_bvh_sources
from dcmm.kinematics import integer_ratio, motion_to_local, resample_local


@dataclass
class PrepareConfig:
    fps: float = 10.0  # target frame rate (paper: 10 fps)
    window: int = 30  # frames per window (paper: 30 = 3 s)
    stride: int = 10  # window stride in target frames (paper: 10 = 1 s)
    source_stride: int | None = None  # dense windows: stride in *source* frames, every phase used
    rotation: str = "euler"  # joint rotation features: "euler" (paper) or "6d" (Zhou et al. 2019)
    test_every: int = 10  # every n-th file (in split order) goes to the test split (~10 %)


class SkeletonLayoutError(DCMMError, ValueError):
    """Files in one dataset do not share joint names and channel layout."""


@dataclass
class MotionDataset:
    spec: FeatureSpec
    config: PrepareConfig
    files: list[str]
    arrays: dict[str, np.ndarray]
    summary: dict = field(default_factory=dict)

    @property
    def frames(self) -> np.ndarray:
        return self.arrays["frames"]

    def window_indices(self, split: str) -> np.ndarray:
        """Window ids of ``split`` ("train", "test" or "all")."""
        test = self.arrays["file_test"][self.arrays["seq_file"][self.arrays["win_seq"]]]
        if split == "all":
            return np.arange(len(test))
        return np.flatnonzero(test if split == "test" else ~test)

    def frame_index(self, windows: np.ndarray) -> np.ndarray:
        """(W, T) row indices into ``frames`` for the given window ids."""
        a = self.arrays
        first = a["seq_start"][a["win_seq"][windows]] + a["win_offset"][windows]
        return first[:, None] + np.arange(self.config.window)[None, :]

    def windows(self, windows: np.ndarray) -> np.ndarray:
        """(W, T, D) float32 normalised windows."""
        return self.frames[self.frame_index(np.asarray(windows))]

    def window_source(self, w: int) -> tuple[str, int]:
        a = self.arrays
        return self.files[int(a["seq_file"][a["win_seq"][w]])], int(a["win_source_frame"][w])

    def save(self, path: str | os.PathLike) -> None:
        meta = {"spec": self.spec.to_dict(), "config": self.config.__dict__, "files": self.files,
                "summary": self.summary}
        with atomic_path(path) as tmp:
            # safetensors writes raw memory: a non-C-contiguous array would be saved scrambled.
            arrays = {k: np.ascontiguousarray(v) for k, v in self.arrays.items()}
            save_file(arrays, str(tmp), metadata={"dcmm_dataset": json.dumps(meta)})

    @classmethod
    def load(cls, path: str | os.PathLike) -> "MotionDataset":
        from safetensors import SafetensorError, safe_open

        try:
            with safe_open(str(path), framework="numpy") as f:
                meta = json.loads((f.metadata() or {})["dcmm_dataset"])
        except (KeyError, OSError, ValueError, SafetensorError) as e:  # SafetensorError: not safetensors
            raise InputError(f"{path}: not a DCMM dataset file ({e}); create one with `dcmm prepare`") from e
        return cls(spec=FeatureSpec.from_dict(meta["spec"]), config=PrepareConfig(**meta["config"]),
                   files=meta["files"], arrays=load_file(str(path)), summary=meta.get("summary", {}))


# --------------------------------------------------------------------------------------------


def parse_name(name: str) -> tuple[str, str]:
    """(content, style) from ``prefix_{content}_{style}_{id}.bvh``; ("other", "other") otherwise."""
    parts = Path(name.split("::")[-1]).stem.split("_")
    return (parts[1], parts[2]) if len(parts) >= 4 else ("other", "other")


def performer_signature(motion: Motion) -> str:
    return hashlib.sha1(np.round(motion.skeleton.offsets, 2).tobytes()).hexdigest()[:8]


def split_files(names: list[str], performers: list[str], test_every: int = 10) -> np.ndarray:
    """Deterministic by-file split (see module docstring). Returns a bool array, True = test."""
    key = lambda i: (*parse_name(names[i]), performers[i],  # noqa: E731
                     hashlib.sha1(Path(names[i].split("::")[-1]).name.encode()).hexdigest())
    order = sorted(range(len(names)), key=key)
    test = np.zeros(len(names), bool)
    test[order[::test_every]] = True
    return test


def _read_one(item: tuple[str, str], fps: float, cfg: PrepareConfig):
    """Worker: parse one file and resample it; returns (name, motion, phases) or (name, reason)."""
    name, text = item
    try:
        m = parse_bvh(text, name)
    except BVHError as e:
        return name, str(e)
    return name, m, _phases(m, fps, cfg)


def _encode_one(args):
    spec, lr, lp = args
    return np.ascontiguousarray(encode(spec, lr, lp)[0], dtype=np.float32)


def _pool_map(fn, items, workers: int, desc: str, progress: bool, chunksize: int = 16):
    """Map over ``items`` in order, in ``workers`` processes when > 1, with a progress bar."""
    bar = dict(total=len(items), desc=desc, unit="file", disable=not progress)
    if workers <= 1:
        return [fn(x) for x in tqdm(items, **bar)]
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    with ctx.Pool(workers) as pool:
        return list(tqdm(pool.imap(fn, items, chunksize=chunksize), **bar))


def _load_all(sources, cfg: PrepareConfig, progress: bool, workers: int):
    """Parse and resample every BVH; returns kept (name, motion, phases) and (name, reason) skips."""
    items = list(iter_bvh_sources(sources))
    results = _pool_map(functools.partial(_read_one, fps=cfg.fps, cfg=cfg), items, workers, "reading BVH", progress)
    kept = [r for r in results if len(r) == 3]
    skipped = [r for r in results if len(r) == 2]
    return kept, skipped


def _check_layouts(motions: list[tuple[str, Motion]]) -> None:
    # Compare with the most common layout, so that the odd file is the one named first.
    sig = Counter(m.skeleton.layout_signature() for _, m in motions).most_common(1)[0][0]
    ref_name, ref = next((n, m) for n, m in motions if m.skeleton.layout_signature() == sig)
    for name, m in motions:
        if m.skeleton.layout_signature() != sig:
            a, b = ref.skeleton, m.skeleton
            detail = (f"joints {b.names[:5]}... vs {a.names[:5]}..." if a.names != b.names
                      else "same joints but different parents or channel layout")
            raise SkeletonLayoutError(
                f"{name} has a different skeleton from {ref_name} ({detail}); clips in one dataset must "
                "share joint names and channel layout (bone offsets may differ): prepare them separately")


def _phases(motion: Motion, fps: float, cfg: PrepareConfig) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Local-pose sequences at ``fps``: one per sampling phase for integer ratios and dense windows."""
    lrot, lpos = motion_to_local(motion)
    k = integer_ratio(motion.fps, fps)
    phases = range(k) if (k and cfg.source_stride is not None) else [0]
    return [(p, *resample_local(lrot, lpos, motion.fps, fps, phase=p)) for p in phases]


def prepare(sources: list[str | os.PathLike], cfg: PrepareConfig = PrepareConfig(), progress: bool = True,
            spec: FeatureSpec | None = None, workers: int | None = None) -> MotionDataset:
    """Build a dataset from BVH sources. ``spec``: reuse a fitted representation instead of fitting.

    ``workers``: processes for reading and encoding (default: all cores, at most 8).
    """
    workers = workers or min(8, os.cpu_count() or 1)
    loaded, skipped = _load_all(sources, cfg, progress, workers)
    if not loaded:
        raise InputError(f"no readable BVH files in {list(map(str, sources))}; skipped: {skipped[:3]}")
    motions = [(n, m) for n, m, _ in loaded]
    short = [n for n, _, ph in loaded if max(len(lr) for _, lr, _ in ph) < cfg.window]  # no window at all
    _check_layouts(motions)
    names = [n for n, _ in motions]
    test = split_files(names, [performer_signature(m) for _, m in motions], cfg.test_every)
    seqs = [(i, p, lr, lp) for i, (_, _, ph) in enumerate(loaded) for p, lr, lp in ph]  # (file, phase, lrot, lpos)
    if spec is None:
        train_clips = [(lr, lp) for i, p, lr, lp in seqs if not test[i] and p == 0 and len(lr) >= 2]
        ref = next((m for (n, m), t in zip(motions, test) if not t), None)
        if ref is None:
            raise InputError(f"all {len(motions)} file(s) fell in the test split (every {cfg.test_every}th file "
                             "goes to test): give more files, or reuse a fitted representation")
        spec = fit_spec(ref.skeleton, ref.values[0], train_clips, cfg.fps, cfg.rotation)
    else:
        spec.check_skeleton(motions[0][1].skeleton, names[0])
    encoded = _pool_map(_encode_one, [(spec, lr, lp) for _, _, lr, lp in seqs], workers, "encoding", progress)

    frames, starts, lens, files, phases = [], [], [], [], []
    win_seq, win_off, win_src = [], [], []
    n = 0
    for s, ((i, p, _, _), x) in enumerate(zip(seqs, encoded)):
        frames.append(x)
        starts.append(n)
        lens.append(len(x))
        files.append(i)
        phases.append(p)
        n += len(x)
        k = motions[i][1].fps / cfg.fps  # source frames per target frame
        step = max(1, round(cfg.source_stride / k)) if cfg.source_stride else cfg.stride
        ki = integer_ratio(motions[i][1].fps, cfg.fps)
        if cfg.source_stride and ki:
            # Dense: source starts 0, S, 2S, ...; those in phase p land on offsets (start - p) / k.
            src = np.arange(0, ki * (len(x) - cfg.window) + p + 1, cfg.source_stride)
            src = src[(src >= p) & ((src - p) % ki == 0)]
            offs = (src - p) // ki
        else:
            offs = np.arange(0, len(x) - cfg.window + 1, step)
            src = np.round(offs * k).astype(int)
        win_seq += [s] * len(offs)
        win_off += list(offs)
        win_src += list(src)

    arrays = {
        "frames": np.concatenate(frames) if frames else np.zeros((0, spec.dim), np.float32),
        "seq_start": np.array(starts, np.int64), "seq_len": np.array(lens, np.int64),
        "seq_file": np.array(files, np.int64), "seq_phase": np.array(phases, np.int64),
        "win_seq": np.array(win_seq, np.int64), "win_offset": np.array(win_off, np.int64),
        "win_source_frame": np.array(win_src, np.int64), "file_test": test,
    }
    ds = MotionDataset(spec=spec, config=cfg, files=names, arrays=arrays)
    ds.summary = {
        "files": len(names), "files_test": int(test.sum()), "windows": len(win_seq),
        "windows_train": int(len(ds.window_indices("train"))), "windows_test": int(len(ds.window_indices("test"))),
        "pose_dims_all": int(len(spec.keep)), "pose_dims": spec.dim,
        "dropped_channels": [nm for nm, k in zip(spec.all_names, spec.keep) if not k],
        "skipped": [{"file": f, "reason": r} for f, r in skipped],
        "shorter_than_window": len(short),
        "test_files": [nm for nm, t in zip(names, test) if t],
    }
    return ds


def format_summary(ds: MotionDataset) -> str:
    s = ds.summary
    lines = [
        f"files: {s['files']} ({s['files_test']} test), skipped: {len(s['skipped'])}, "
        f"shorter than one window: {s['shorter_than_window']}",
        f"windows: {s['windows']} (train {s['windows_train']}, test {s['windows_test']}), "
        f"{ds.config.window} frames at {ds.config.fps:g} fps",
        f"pose dims: {s['pose_dims']} (of {s['pose_dims_all']}; dropped as never moving: "
        f"{', '.join(s['dropped_channels']) or 'none'})",
    ]
    for f in s["skipped"][:20]:
        lines.append(f"  skipped {f['file']}: {f['reason']}")
    diag = ds.spec.diagnostics
    if diag.get("channels"):
        lines.append("channel ranges, 0.1-99.9 percentile (degrees; file order before -> features after):")
        for name, c in diag["channels"].items():
            b = "      -         " if c["before"] is None else f"[{c['before'][0]:8.2f}, {c['before'][1]:8.2f}]"
            lines.append(f"  {name:18s} {b} -> [{c['after'][0]:8.2f}, {c['after'][1]:8.2f}]"
                         f"{'' if c['kept'] else '  dropped'}")
    return "\n".join(lines)
