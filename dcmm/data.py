"""Dataset preparation: BVH sources -> one file of normalised feature sequences and windows.

Storage (safetensors; metadata JSON under the key ``dcmm_dataset``):
- ``frames`` (N, D) float32: normalised pose vectors of every sequence, concatenated. A sequence
  is one source file at the target fps and one sampling phase (30 fps -> 10 fps has phases 0, 1, 2);
- ``seq_start``, ``seq_len``, ``seq_file``, ``seq_phase`` (S,) int64: where each sequence lies;
- ``win_seq``, ``win_offset``, ``win_source_frame`` (W,) int64: window w is frames
  ``seq_start[win_seq[w]] + win_offset[w] + arange(window)``, and starts at ``win_source_frame[w]``
  of its source file (counted at the file's own frame rate);
- ``file_test`` (F,) bool: files held out whole (the by-file split);
- ``win_test`` (W,) bool: the train/test split of each window (absent in files written before the
  time split existed: there it is ``file_test`` of the window's file).
Windows are cut on the fly (:meth:`MotionDataset.windows`), so dense windows cost no extra storage.

Split modes (``PrepareConfig.split``; "auto" picks "files" from ``SPLIT_FILES_FROM`` files up, else
"time"): "files" holds out whole files (below); "time" holds out the end of every take that is long
enough (:func:`time_cut`: its last 10 %, at least one window), and training windows end before that
part starts, so no frame is shared; "none" keeps everything for training (no test split).

By-file split (stable: a function of file names and skeletons only): files are grouped by
(content, style, performer), where content and style come from ``{prefix}_{content}_{style}_{id}``
names and the performer is the skeleton's bone-offset signature; inside each group files are
ordered by the SHA-1 of their base name and every 10th (ranks 0, 10, 20, ... counted across the
concatenated groups) goes to test. This gives ~10 % test, spread over contents, styles and
performers.
"""
from __future__ import annotations

import functools
import hashlib
import math
import multiprocessing as mp
import json
import os
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file
from tqdm import tqdm

from dcmm.errors import DCMMError, InputError
from dcmm.features import FeatureSpec, encode, fit_spec
from dcmm.io.bvh import BVHError, Motion, parse_bvh
from dcmm.io.files import atomic_path, iter_bvh_sources
from dcmm.kinematics import integer_ratio, motion_to_local, resample_local
from dcmm.mirror import MIRRORED, add_mirrored_takes


SPLIT_FILES_FROM = 20  # "auto" split: by file from this many files up (2 test files at 10 %), else by time
DENSE_BELOW = 2000  # "auto" dense windows below this many sparse windows (the shared data has ~35,000)
MIN_TRAIN_WINDOWS = 2000  # the summary warns below this: 1 and 5 files (379, 1750) gave replays (README "Your own data")
SPLITS = ("auto", "files", "time", "none")


@dataclass
class PrepareConfig:
    fps: float = 10.0  # target frame rate (paper: 10 fps)
    window: int = 30  # frames per window (paper: 30 = 3 s)
    stride: int = 10  # window stride in target frames (paper: 10 = 1 s)
    source_stride: int | None = None  # dense windows: stride in *source* frames, every phase used
    rotation: str = "euler"  # joint rotation features: "euler" (paper) or "6d" (Zhou et al. 2019)
    test_every: int = 10  # every n-th file (in split order) goes to the test split (~10 %)
    split: str = "auto"  # "files", "time", "none" or "auto" (files from SPLIT_FILES_FROM files up, else time)
    test_fraction: float = 0.1  # time split: the last 10 % of each take is test (as the by-file split's ~10 %)
    dense_below: int = DENSE_BELOW  # no source_stride given and fewer sparse windows than this: dense windows
    mirror: bool = False  # add each training take's left-right mirror image (dcmm.mirror); test stays real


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
        a = self.arrays
        test = a["win_test"] if "win_test" in a else a["file_test"][a["seq_file"][a["win_seq"]]]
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
    mirrored = name.endswith(MIRRORED)
    parts = Path(name.removesuffix(MIRRORED).split("::")[-1]).stem.split("_")
    if len(parts) < 4:
        return "other", "other"
    swap = {"left": "right", "right": "left"}
    return "-".join(swap.get(w, w) for w in parts[1].split("-")) if mirrored else parts[1], parts[2]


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


MAX_CHANNEL_VALUE = 1e6  # 10 km of travel or a million degrees of unwrapped turn; far past it float32 overflows


def _read_one(item: tuple[str, str], fps: float, cfg: PrepareConfig):
    """Worker: parse one file and resample it; returns (name, motion, phases) or (name, reason)."""
    name, text = item
    try:
        m = parse_bvh(text, name)
    except BVHError as e:
        return name, str(e)
    if len(m.values) == 0:  # a valid BVH of no frames: nothing to learn from, nor to fit the features on
        return name, "the file has no frames"
    if np.abs(m.values).max(initial=0) > MAX_CHANNEL_VALUE:  # finite in float64, not in the float32 dataset
        f, c = np.unravel_index(np.abs(m.values).argmax(), m.values.shape)
        return name, (f"frame {f + 1}, channel {c + 1}: {m.values[f, c]:g} is beyond +/-{MAX_CHANNEL_VALUE:g} "
                      "(centimetres or degrees): not a capture")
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
            k = next((i for i, (x, y) in enumerate(zip(a.names, b.names)) if x != y), min(len(a.names), len(b.names)))
            detail = (f"joint {k} is {(b.names + ['none'])[k]!r}, not {(a.names + ['none'])[k]!r}; {len(b.names)} "
                      f"joints vs {len(a.names)}" if a.names != b.names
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


def choose_split(requested: str, n_files: int) -> str:
    """The split mode for ``n_files`` files: ``requested``, or for "auto" by file from
    ``SPLIT_FILES_FROM`` files up (enough for a test file per ~10) and by time below."""
    if requested not in SPLITS:
        raise InputError(f"split must be one of {', '.join(SPLITS)}, not {requested!r}")
    if requested != "auto":
        return requested
    return "files" if n_files >= SPLIT_FILES_FROM else "time"


def sparse_window_count(lengths: list[int], cfg: PrepareConfig) -> int:
    """Windows of ``cfg.window`` frames every ``cfg.stride`` frames in sequences of ``lengths``
    (a sequence of exactly one window's length holds one)."""
    return sum(max(0, (n - cfg.window) // cfg.stride + 1) for n in lengths)


def _resolve_dense(cfg: PrepareConfig, loaded: list) -> tuple[PrepareConfig, list, bool]:
    """Dense windows (source stride 1, every phase) when no stride in source frames was asked for
    and the sparse windows number fewer than ``cfg.dense_below``: small data needs every phase."""
    if cfg.source_stride is not None or not cfg.dense_below:
        return cfg, loaded, False
    if sparse_window_count([len(ph[0][1]) for _, _, ph in loaded], cfg) >= cfg.dense_below:
        return cfg, loaded, False
    dense = replace(cfg, source_stride=1)
    return dense, [(name, m, _phases(m, cfg.fps, dense)) for name, m, _ in loaded], True


def time_cut(n_frames: int, cfg: PrepareConfig) -> int | None:
    """First target frame of a take's test part under the time split; None: no test part.

    The test part is the take's last ``test_fraction`` of frames, at least one window long so that
    it holds a test window. A take shorter than 4 windows (12 s at the defaults) has no test part:
    a one-window test part would take more than a quarter of it away from training.
    """
    if n_frames < 4 * cfg.window:
        return None
    return n_frames - max(math.ceil(cfg.test_fraction * n_frames), cfg.window)


def _window_starts(n: int, phase: int, src_fps: float, cfg: PrepareConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(offsets into the sequence, source start frames, start times in target frames) of the
    windows of one sequence of ``n`` target frames in sampling phase ``phase``."""
    k = src_fps / cfg.fps  # source frames per target frame
    ki = integer_ratio(src_fps, cfg.fps)
    if cfg.source_stride and ki:
        # Dense: source starts 0, S, 2S, ...; those in phase p land on offsets (start - p) / k.
        src = np.arange(0, ki * (n - cfg.window) + phase + 1, cfg.source_stride)
        src = src[(src >= phase) & ((src - phase) % ki == 0)]
        offs = (src - phase) // ki
        return offs, src, offs + phase / ki
    step = max(1, round(cfg.source_stride / k)) if cfg.source_stride else cfg.stride
    offs = np.arange(0, n - cfg.window + 1, step)
    return offs, np.round(offs * k).astype(int), offs.astype(float)


def _split_windows(start: np.ndarray, cut: int | None, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(keep, test) masks of windows starting at target times ``start`` for a test part from
    ``cut``: train windows end before ``cut``, test windows start at or after it, and the windows
    that straddle it are dropped so that no frame is in both splits. ``cut`` None: all train."""
    if cut is None:
        return np.ones(len(start), bool), np.zeros(len(start), bool)
    eps = 1e-6  # start times of other phases are fractions of a target frame
    train = start + (window - 1) < cut - eps  # the last frame is before the cut
    test = start >= cut - eps
    return train | test, test


def _no_window(cfg: PrepareConfig, seqs) -> InputError:
    longest = max(len(lr) for _, _, lr, _ in seqs)
    return InputError(f"no take holds one window ({cfg.window} frames = {cfg.window / cfg.fps:g} s at {cfg.fps:g} fps; "
                      f"the longest has {longest} frames there): give longer takes, or a shorter --window")


def _fit_clips(seqs, test_file: np.ndarray, cuts: list[int | None]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Training frames of phase 0 of every file (before its time cut; none for test files)."""
    clips = [(lr[:cuts[i]], lp[:cuts[i]]) for i, p, lr, lp in seqs if p == 0 and not test_file[i]]
    return [c for c in clips if len(c[0]) >= 2]


def _out_of_range(spec: FeatureSpec, encoded: list[np.ndarray]) -> dict:
    """How many encoded values fall outside the spec's [-1, 1] range (data prepared with another
    data set's scaling, e.g. a model's): kept as they are, counted for the summary."""
    x = np.concatenate(encoded) if encoded else np.zeros((0, spec.dim))
    outside = np.abs(x) > 1.0 + 1e-6
    per_channel = outside.sum(0)
    worst = np.argsort(-per_channel)[:5]
    return {"values": int(outside.sum()), "of": int(x.size), "max_abs": float(np.abs(x).max(initial=0.0)),
            "channels": {spec.names[c]: int(per_channel[c]) for c in worst if per_channel[c]}}


def _layout(seqs, encoded, fps: list[float], cuts: list, test_file: np.ndarray, mirrored: set[int],
            cfg: PrepareConfig, dim: int) -> dict[str, np.ndarray]:
    """The dataset's arrays (module docstring): the encoded sequences end to end, and their windows."""
    frames, starts, lens, files, phases = [], [], [], [], []
    win_seq, win_off, win_src, win_test = [], [], [], []
    n = 0
    for s, ((i, p, _, _), x) in enumerate(zip(seqs, encoded)):
        frames.append(x)
        starts.append(n)
        lens.append(len(x))
        files.append(i)
        phases.append(p)
        n += len(x)
        offs, src, t = _window_starts(len(x), p, fps[i], cfg)
        keep, test = _split_windows(t, cuts[i], cfg.window)
        if i in mirrored:  # a mirror image trains only: its take's held-out end is dropped
            keep, test = keep & ~test, np.zeros_like(test)
        win_seq += [s] * int(keep.sum())
        win_off += list(offs[keep])
        win_src += list(src[keep])
        win_test += list(test[keep] | test_file[i])

    return {
        "frames": np.concatenate(frames) if frames else np.zeros((0, dim), np.float32),
        "seq_start": np.array(starts, np.int64), "seq_len": np.array(lens, np.int64),
        "seq_file": np.array(files, np.int64), "seq_phase": np.array(phases, np.int64),
        "win_seq": np.array(win_seq, np.int64), "win_offset": np.array(win_off, np.int64),
        "win_source_frame": np.array(win_src, np.int64), "file_test": test_file,
        "win_test": np.array(win_test, bool),
    }


def prepare(sources: list[str | os.PathLike], cfg: PrepareConfig | None = None, progress: bool = True,
            spec: FeatureSpec | None = None, workers: int | None = None) -> MotionDataset:
    """Build a dataset from BVH sources. ``spec``: encode with a fitted representation (e.g. a
    model's, for fine-tuning) instead of fitting one; values outside its range are kept and counted.

    ``workers``: processes for reading and encoding (default: all cores, at most 8).
    """
    cfg = PrepareConfig() if cfg is None else cfg
    workers = workers or min(8, os.cpu_count() or 1)
    given_spec = spec is not None
    if spec is not None and (spec.fps != cfg.fps or spec.rotation != cfg.rotation):
        raise InputError(f"the given feature spec is {spec.rotation} at {spec.fps:g} fps but the settings ask for "
                         f"{cfg.rotation} at {cfg.fps:g} fps: use the spec's frame rate and rotation features")
    loaded, skipped = _load_all(sources, cfg, progress, workers)
    if not loaded:
        raise InputError(f"no readable BVH files in {list(map(str, sources))}; skipped: {skipped[:3]}")
    motions = [(n, m) for n, m, _ in loaded]
    _check_layouts(motions)
    cfg, loaded, dense_auto = _resolve_dense(cfg, loaded)
    short = [n for n, _, ph in loaded if max(len(lr) for _, lr, _ in ph) < cfg.window]  # no window at all
    names = [n for n, _ in motions]
    split = choose_split(cfg.split, len(names))
    if split == "files":
        test_file = split_files(names, [performer_signature(m) for _, m in motions], cfg.test_every)
    else:
        test_file = np.zeros(len(names), bool)
    # Time split: each file's cut in target frames of phase 0 (= source time, shared by all phases).
    cuts = [time_cut(len(ph[0][1]), cfg) if split == "time" else None for _, _, ph in loaded]
    seqs = [(i, p, lr, lp) for i, (_, _, ph) in enumerate(loaded) for p, lr, lp in ph]  # (file, phase, lrot, lpos)
    mirrored: set[int] = set()
    if cfg.mirror:
        names, test_file, cuts, motions, seqs, mirrored = add_mirrored_takes(names, test_file, cuts, motions, seqs)
    if spec is None:
        ref = next((m for (n, m), t in zip(motions, test_file) if not t), None)
        if ref is None:
            raise InputError(f"all {len(motions)} file(s) fell in the test split (every {cfg.test_every}th file "
                             "goes to test): use --split time (hold out the end of each take), give more files, "
                             "or reuse a fitted representation")
        clips = _fit_clips(seqs, test_file, cuts)
        if not clips:  # a take of one frame, or --fps 0.001: nothing to fit the features on (a traceback before)
            raise _no_window(cfg, seqs)
        spec = fit_spec(ref.skeleton, ref.values[0], clips, cfg.fps, cfg.rotation)
    else:
        spec.check_skeleton(motions[0][1].skeleton, names[0])
    encoded = _pool_map(_encode_one, [(spec, lr, lp) for _, _, lr, lp in seqs], workers, "encoding", progress)

    arrays = _layout(seqs, encoded, [m.fps for _, m in motions], cuts, test_file, mirrored, cfg, spec.dim)
    if not len(arrays["win_seq"]):  # refused before anything is written: a dataset of no window trains nothing
        raise _no_window(cfg, seqs)
    ds = MotionDataset(spec=spec, config=replace(cfg, split=split), files=names, arrays=arrays)
    ds.summary = {
        "files": len(names), "files_test": int(test_file.sum()), "files_mirrored": len(mirrored),
        "windows": len(arrays["win_seq"]),
        "windows_train": int(len(ds.window_indices("train"))), "windows_test": int(len(ds.window_indices("test"))),
        "split": split, "split_auto": cfg.split == "auto", "dense_auto": dense_auto,
        "takes_with_test_part": sum(c is not None for c in cuts),
        "pose_dims_all": int(len(spec.keep)), "pose_dims": spec.dim,
        "dropped_channels": [nm for nm, k in zip(spec.all_names, spec.keep) if not k],
        "skipped": [{"file": f, "reason": r} for f, r in skipped],
        "shorter_than_window": len(short),
        "test_files": [nm for nm, t in zip(names, test_file) if t],
        "out_of_range": _out_of_range(spec, encoded) if given_spec else None,
    }
    return ds
