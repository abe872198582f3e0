"""Dataset preparation: window counts, window provenance, split, file format, bad inputs."""
from __future__ import annotations

import math
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from dcmm.data import (MIN_TRAIN_WINDOWS, MotionDataset, PrepareConfig, SkeletonLayoutError, parse_name, prepare,
                       split_files)
from dcmm.datasummary import format_summary
from dcmm.errors import InputError
from dcmm.features import encode
from dcmm.io.bvh import read_bvh
from dcmm.kinematics import motion_to_local, resample_local
from tests.conftest import real_members, spread
from tests.synthetic import format_text, make_skeleton, make_values

WINDOW, TARGET_FPS = 30, 10.0
SPAN = 3 * (WINDOW - 1)  # source frames a window spans beyond its first, at 30 fps (87)

# (content, style, id, frames at 30 fps): long, exactly one dense window (88), one short of it
# (87), shorter than one window (60), and lengths in every residue mod 3.
CLIPS = [("walk", "normal", 1, 150), ("walk", "normal", 2, 97), ("walk", "active", 3, 88),
         ("walk", "active", 4, 87), ("run", "normal", 5, 200), ("run", "normal", 6, 121),
         ("run", "active", 7, 60), ("run", "active", 8, 133), ("wave-left-hand", "normal", 9, 95),
         ("wave-left-hand", "normal", 10, 178), ("wave-left-hand", "active", 11, 110),
         ("wave-left-hand", "active", 12, 142)]
SKELETON_SEED = 31
# The by-file split with sparse windows, as the shared data gets it (12 files alone would get the
# time split and dense windows: tested below).
BY_FILE = dict(split="files", dense_below=0)


def clip_name(content, style, i):
    return f"dataset-2_{content}_{style}_{i:03d}.bvh"


def clip_text(frames: int, motion_seed: int, frame_time: float = 1 / 30, scale: float = 1.0,
              num_joints: int = 9) -> str:
    skel = make_skeleton(num_joints, channels=3, orders="ZXY", seed=SKELETON_SEED)
    skel["offsets"] = skel["offsets"] * scale  # another performer: same layout, other bone lengths
    values = make_values(skel, frames, frame_time, seed=motion_seed)
    return format_text(skel, values, frame_time)


def write_clips(folder: Path, clips=CLIPS) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for content, style, i, frames in clips:
        p = folder / clip_name(content, style, i)
        p.write_text(clip_text(frames, motion_seed=i, scale=1.0 if i % 2 else 1.07))
        paths.append(p)
    return paths


def frames_by_file(ds) -> dict[str, int]:
    return {f: read_bvh(f).num_frames for f in ds.files}


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("clips")
    write_clips(d)
    return d


@pytest.fixture(scope="module")
def ds(folder):
    return prepare([folder], PrepareConfig(**BY_FILE), progress=False, workers=1)


@pytest.fixture(scope="module")
def dense(folder):
    return prepare([folder], PrepareConfig(source_stride=1, split="files"), progress=False, workers=1)


# ------------------------------------------------------------------ windows

def test_default_windows(ds):
    assert ds.config.fps == TARGET_FPS and ds.config.window == WINDOW and ds.config.stride == 10
    assert ds.summary["files"] == len(CLIPS) and ds.summary["skipped"] == []
    a = ds.arrays
    assert set(a["seq_phase"]) == {0}  # one sequence per file: phase 0 only
    expected = {}
    for f, F in frames_by_file(ds).items():
        n = math.ceil(F / 3)  # frames 0, 3, 6, ... at 10 fps
        expected[f] = (n - WINDOW) // 10 + 1 if n >= WINDOW else 0
    got = Counter(ds.window_source(w)[0] for w in range(len(a["win_seq"])))
    assert {f: got.get(f, 0) for f in expected} == expected
    assert ds.summary["windows"] == sum(expected.values())
    assert ds.summary["shorter_than_window"] == sum(F < 88 for *_, F in CLIPS)
    np.testing.assert_array_equal(a["win_source_frame"], a["win_offset"] * 3)  # stride 10 at 10 fps = 30 source
    assert np.all(a["win_offset"] % 10 == 0)
    w = ds.windows(np.arange(len(a["win_seq"])))
    assert w.shape == (len(a["win_seq"]), WINDOW, ds.spec.dim) and w.dtype == np.float32
    assert ds.summary["windows_train"] + ds.summary["windows_test"] == ds.summary["windows"]


def test_dense_windows_count(dense):
    """source_stride=1: a window may start at every source frame: F - 87 windows per file."""
    a = dense.arrays
    frames = frames_by_file(dense)
    expected = {f: max(0, F - SPAN) for f, F in frames.items()}
    assert len(a["win_seq"]) == sum(expected.values()) == sum(max(0, F - SPAN) for *_, F in CLIPS)
    starts: dict[str, list[int]] = {}
    for w in range(len(a["win_seq"])):
        f, s = dense.window_source(w)
        starts.setdefault(f, []).append(s)
    for f, F in frames.items():
        assert sorted(starts.get(f, [])) == list(range(F - SPAN))  # each source start exactly once
    assert set(a["seq_phase"]) == {0, 1, 2}
    # the phase of a window's sequence is its source start mod 3
    np.testing.assert_array_equal(a["seq_phase"][a["win_seq"]], a["win_source_frame"] % 3)


def _check_window_sources(ds, windows):
    cache = {}
    for w in windows:
        f, start = ds.window_source(int(w))
        if f not in cache:
            cache[f] = motion_to_local(read_bvh(f))
        lrot, lpos = cache[f]
        # re-encode from the file's own frames: start, start + 3, ... to the end of the file (the
        # frame after the window gives its last velocity)
        x, _ = encode(ds.spec, lrot[start::3], lpos[start::3])
        np.testing.assert_allclose(ds.windows([w])[0], x[:WINDOW], atol=2e-5, err_msg=f"window {w} ({f}@{start})")


def test_window_source_reproduces_windows(ds):
    _check_window_sources(ds, range(len(ds.arrays["win_seq"])))


def test_dense_window_source_reproduces_windows(dense):
    n = len(dense.arrays["win_seq"])
    _check_window_sources(dense, sorted(set(range(0, n, 13)) | {n - 1}))


# ------------------------------------------------------------------ split

def test_split_is_deterministic(folder, ds):
    again = prepare([folder], PrepareConfig(**BY_FILE), progress=False, workers=1)
    np.testing.assert_array_equal(again.arrays["file_test"], ds.arrays["file_test"])
    assert again.files == ds.files
    for k in ds.arrays:
        np.testing.assert_array_equal(again.arrays[k], ds.arrays[k])
    test = [f for f, t in zip(ds.files, ds.arrays["file_test"]) if t]
    assert ds.summary["test_files"] == test and ds.summary["files_test"] == 2  # ranks 0 and 10 of 12
    assert len({parse_name(f)[0] for f in test}) == 2  # in two different contents


def test_split_fraction_and_spread():
    """Every 10th file of each (content, style, performer) ordering: ~10 % test, in every content."""
    rng = np.random.default_rng(0)
    contents = ["walk", "run", "wave-left-hand", "raise-up-both-hands", "walk-turn-left"]
    styles = ["normal", "active", "elderly"]
    names, performers = [], []
    for c in contents:
        for s in styles:
            for i in range(int(rng.integers(5, 40))):
                names.append(f"Bandai/data/dataset-2_{c}_{s}_{i:03d}.bvh")
                performers.append(f"p{rng.integers(3)}")
    test = split_files(names, performers)
    assert test.sum() == math.ceil(len(names) / 10)
    for c in contents:
        n = sum(parse_name(x)[0] == c for x in names)
        k = sum(t for x, t in zip(names, test) if parse_name(x)[0] == c)
        assert k in (n // 10, -(-n // 10)), (c, n, k)  # floor or ceil of a tenth
    # a function of the names (and performers) alone: input order does not matter
    perm = rng.permutation(len(names))
    test2 = split_files([names[i] for i in perm], [performers[i] for i in perm])
    np.testing.assert_array_equal(test2, test[perm])
    # and of base names, not folders
    moved = split_files([n.replace("Bandai/data/", "elsewhere/x.zip::") for n in names], performers)
    np.testing.assert_array_equal(moved, test)


def test_parse_name():
    assert parse_name("a/b/dataset-2_walk-turn-left_active_041.bvh") == ("walk-turn-left", "active")
    assert parse_name("x.zip::data/dataset-2_run_feminine_021.bvh") == ("run", "feminine")
    assert parse_name("clip.bvh") == ("other", "other")


# ------------------------------------------------------------------ file format

def test_save_load_round_trip(ds, tmp_path):
    path = tmp_path / "ds.safetensors"
    ds.save(path)
    back = MotionDataset.load(path)
    assert back.files == ds.files and back.config == ds.config and back.summary == ds.summary
    assert set(back.arrays) == set(ds.arrays)
    for k, v in ds.arrays.items():
        assert back.arrays[k].dtype == v.dtype, k
        np.testing.assert_array_equal(back.arrays[k], v)
    assert back.spec.names == ds.spec.names
    np.testing.assert_array_equal(back.spec.keep, ds.spec.keep)
    np.testing.assert_array_equal(back.spec.lo, ds.spec.lo)
    np.testing.assert_array_equal(back.spec.hi, ds.spec.hi)
    w = back.window_indices("train")
    np.testing.assert_array_equal(w, ds.window_indices("train"))
    np.testing.assert_array_equal(back.windows(w[:20]), ds.windows(w[:20]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds.safetensors"]  # no temp file left


def test_load_rejects_other_files(tmp_path):
    from safetensors.numpy import save_file

    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00" * 64)
    plain = tmp_path / "plain.safetensors"  # a safetensors file, but not a dataset
    save_file({"a": np.zeros(3)}, str(plain))
    for path in [garbage, plain, tmp_path / "missing.safetensors"]:
        with pytest.raises(ValueError, match="not a DCMM dataset"):
            MotionDataset.load(path)


def test_window_indices_partition(ds):
    tr, te, al = ds.window_indices("train"), ds.window_indices("test"), ds.window_indices("all")
    assert len(tr) and len(te)
    np.testing.assert_array_equal(np.sort(np.concatenate([tr, te])), al)
    test_files = set(ds.summary["test_files"])
    assert all(ds.window_source(w)[0] in test_files for w in te)
    assert not any(ds.window_source(w)[0] in test_files for w in tr)


# ------------------------------------------------------------------ bad and unusual inputs

@pytest.mark.parametrize("odd_first", [False, True])
def test_different_layout_raises_naming_the_file(tmp_path, odd_first):
    paths = write_clips(tmp_path, CLIPS[:4])
    odd = tmp_path / ("dataset-2_aaa_normal_099.bvh" if odd_first else "dataset-2_zzz_normal_099.bvh")
    odd.write_text(clip_text(120, motion_seed=99, num_joints=8))
    with pytest.raises(SkeletonLayoutError) as e:
        prepare([tmp_path], PrepareConfig(**BY_FILE), progress=False, workers=1)
    msg = str(e.value)
    assert msg.startswith(f"{odd} has a different skeleton from "), msg  # the odd one is blamed
    assert any(str(p) in msg for p in paths)
    assert "joints vs" in msg and "8 joints" in msg, msg  # where they part, not the same first five names twice


def test_malformed_file_is_skipped_and_reported(tmp_path):
    write_clips(tmp_path, CLIPS[:6])
    bad = tmp_path / "dataset-2_walk_normal_050.bvh"
    lines = clip_text(120, motion_seed=50).splitlines()
    lines[-5] = lines[-5] + " 1.0"  # one frame line with an extra value
    bad.write_text("\n".join(lines) + "\n")
    ds = prepare([tmp_path], PrepareConfig(**BY_FILE), progress=False, workers=1)
    assert ds.summary["files"] == 6 and str(bad) not in ds.files
    (skip,) = ds.summary["skipped"]
    assert skip["file"] == str(bad)
    assert f"line {len(lines) - 4}:" in skip["reason"]
    assert f"has {len(lines[-5].split())} values but the hierarchy declares 30 channels" in skip["reason"]


def test_non_integer_frame_rate(tmp_path):
    """A 24 fps file next to 30 fps ones: resampled by interpolation, windows every 10 target frames."""
    write_clips(tmp_path, CLIPS[:5])
    odd = tmp_path / "dataset-2_run_active_077.bvh"
    F = 130
    odd.write_text(clip_text(F, motion_seed=77, frame_time=1 / 24))
    for cfg in [PrepareConfig(**BY_FILE), PrepareConfig(source_stride=1, split="files")]:
        ds = prepare([tmp_path], cfg, progress=False, workers=1)
        assert str(odd) in ds.files
        motion = read_bvh(odd)
        lrot, lpos = resample_local(*motion_to_local(motion), motion.fps, TARGET_FPS)
        n = len(lrot)
        assert n == math.floor((F - 1) / motion.fps * TARGET_FPS + 1e-6) + 1
        x, _ = encode(ds.spec, lrot, lpos)
        ws = [w for w in range(len(ds.arrays["win_seq"])) if ds.window_source(w)[0] == str(odd)]
        step = 10 if cfg.source_stride is None else 1  # dense: every target frame (1 source frame < 1 target)
        offs = ds.arrays["win_offset"][ws]
        np.testing.assert_array_equal(offs, np.arange(0, n - WINDOW + 1, step))
        np.testing.assert_array_equal(ds.arrays["win_source_frame"][ws], np.round(offs * motion.fps / TARGET_FPS))
        for w, o in zip(ws, offs):
            np.testing.assert_allclose(ds.windows([w])[0], x[o:o + WINDOW], atol=2e-5)


def test_zip_source_and_workers(tmp_path, folder, ds):
    """A zip of the same files gives the same dataset (names aside), with worker processes too."""
    archive = tmp_path / "clips.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for f in sorted(folder.iterdir()):
            zf.writestr(f"data/{f.name}", f.read_text())
    z = prepare([archive], PrepareConfig(**BY_FILE), progress=False, workers=2)
    assert [f.split("::")[1] for f in z.files] == [f"data/{Path(f).name}" for f in ds.files]
    for k in ds.arrays:
        np.testing.assert_array_equal(z.arrays[k], ds.arrays[k])


# ------------------------------------------------------------------ real data

def test_real_subset_pose_dims(real_zip, tmp_path):
    members = spread(real_members(real_zip), 30)
    sub = tmp_path / "subset.zip"
    with zipfile.ZipFile(real_zip) as src, zipfile.ZipFile(sub, "w") as dst:
        for m in members:
            dst.writestr(m, src.read(m))
    ds = prepare([sub], PrepareConfig(dense_below=0), progress=False, workers=1)
    spec = ds.spec
    assert ds.summary["files"] == 30 and ds.summary["skipped"] == []
    assert spec.skeleton.names[spec.root] == "Hips"
    assert len(spec.keep) == 66  # 6 root channels + 3 Euler angles for each of 20 joints below Hips
    assert spec.dim == 62
    assert sorted(ds.summary["dropped_channels"]) == ["LowerArm_L.Z", "LowerArm_R.Z", "Shoulder_L.Y",
                                                      "Shoulder_R.Y"]
    assert ds.summary["files_test"] == 3
    tr = ds.window_indices("train")
    x = ds.windows(tr)
    assert x.min() >= -1 - 1e-6 and x.max() <= 1 + 1e-6


# ------------------------------------------------------------------ small data: time split, dense default

def _one_take(folder: Path, seconds: float, fps: float = 120.0, num_joints: int = 30, seed: int = 5) -> Path:
    """One long take on a non-human rig (other joint count and frame rate than the shared data)."""
    from tests.synthetic import make_bvh_text

    folder.mkdir(parents=True, exist_ok=True)
    p = folder / "take.bvh"
    p.write_text(make_bvh_text(num_joints, frames=round(seconds * fps), frame_time=1 / fps, orders="XYZ",
                               seed=seed, motion_seed=seed + 1))
    return p


@pytest.fixture(scope="module")
def one_take(tmp_path_factory):
    path = _one_take(tmp_path_factory.mktemp("take"), seconds=40.0)
    return path, prepare([path], PrepareConfig(), progress=False, workers=1)


def test_one_file_prepares_with_a_time_split(one_take):
    path, ds = one_take
    s, a = ds.summary, ds.arrays
    assert s["split"] == "time" and s["split_auto"] and ds.config.split == "time"
    assert s["dense_auto"] and ds.config.source_stride == 1  # 40 s = 37 sparse windows: dense
    assert s["files_test"] == 0 and not a["file_test"].any()
    train, test = ds.window_indices("train"), ds.window_indices("test")
    assert len(train) and len(test) and s["windows_train"] == len(train) and s["windows_test"] == len(test)
    n = read_bvh(path).num_frames  # 4800 source frames at 120 fps = 400 target frames
    k, span = 12, 12 * (WINDOW - 1)  # source frames per target frame; a window's extent beyond its start
    cut = 400 - max(math.ceil(0.1 * 400), WINDOW)  # target frame 360: source frame 4320
    src = a["win_source_frame"]
    assert src[train].max() + span < cut * k <= src[test].min()  # no source frame in both splits
    # every source start that fits entirely on one side is a window: nothing else is dropped
    assert sorted(src[train]) == list(range(cut * k - span))
    assert sorted(src[test]) == list(range(cut * k, n - span))
    text = format_summary(ds)
    assert "split: by time inside files" in text and "chosen automatically for 1 files" in text
    assert "1 of 1 takes have a test part" in text
    assert "dense windows (every source frame) chosen" in text
    _check_window_sources_fps(ds, [train[0], train[-1], test[0], test[-1]], k)


def _check_window_sources_fps(ds, windows, k):
    for w in windows:
        f, start = ds.window_source(int(w))
        lrot, lpos = motion_to_local(read_bvh(f))
        x, _ = encode(ds.spec, lrot[start::k], lpos[start::k])
        np.testing.assert_allclose(ds.windows([w])[0], x[:WINDOW], atol=2e-5)


def test_time_split_fits_the_representation_on_the_train_part_only(one_take, tmp_path):
    path, ds = one_take
    m = read_bvh(path)
    lrot, lpos = resample_local(*motion_to_local(m), m.fps, TARGET_FPS)
    x, _ = encode(ds.spec, lrot[:360], lpos[:360])  # the train part of phase 0
    np.testing.assert_allclose([x.min(), x.max()], [-1.0, 1.0], atol=1e-6)  # its own min/max scale it


@pytest.mark.parametrize("split", ["none", "files"])
def test_split_override(one_take, split):
    path, _ = one_take
    if split == "files":
        with pytest.raises(ValueError, match="use --split time"):
            prepare([path], PrepareConfig(split=split), progress=False, workers=1)
        return
    ds = prepare([path], PrepareConfig(split=split), progress=False, workers=1)
    assert ds.summary["split"] == "none" and not ds.summary["split_auto"]
    assert ds.summary["windows_test"] == 0 and ds.summary["windows_train"] == 4800 - 12 * (WINDOW - 1)
    assert "split: none" in format_summary(ds) and "no test split" in format_summary(ds)


def test_bad_split_name_is_refused(one_take):
    with pytest.raises(ValueError, match="split must be one of auto, files, time, none"):
        prepare([one_take[0]], PrepareConfig(split="random"), progress=False, workers=1)


def test_short_takes_stay_whole_in_train_and_the_summary_says_so(tmp_path):
    """Two short 120 fps clips (3.0 s and 2.7 s, as in the issue): both train, nothing held out."""
    from tests.synthetic import make_bvh_text

    for name, frames, seed in [("a.bvh", 360, 1), ("b.bvh", 324, 2)]:
        (tmp_path / name).write_text(make_bvh_text(30, frames=frames, frame_time=1 / 120, seed=3, motion_seed=seed))
    ds = prepare([tmp_path], PrepareConfig(), progress=False, workers=1)
    assert ds.summary["split"] == "time" and ds.summary["windows_test"] == 0
    # dense: the 3.0 s clip holds 12 windows (one per 120 fps phase), the 2.7 s clip none
    assert ds.summary["windows_train"] == 12 and ds.summary["shorter_than_window"] == 1
    text = format_summary(ds)
    assert f"warning: 12 training windows; below {MIN_TRAIN_WINDOWS}" in text
    assert "no test windows" in text


@pytest.mark.parametrize("fps,frame_time", [(120, 1 / 120), (120, 0.0083), (30, 1 / 30), (30, 0.0333),
                                            (25, 0.04), (24, 1 / 24), (24, 0.0417), (10, 0.1)])
def test_a_clip_of_exactly_one_window_is_one_window(tmp_path, fps, frame_time):
    """3.0 s (30 frames at 10 fps) of source frames: one sparse window, not 'shorter than one'."""
    from tests.synthetic import make_bvh_text

    (tmp_path / "one.bvh").write_text(make_bvh_text(7, frames=round(3.0 * fps), frame_time=frame_time, seed=2))
    ds = prepare([tmp_path], PrepareConfig(split="none", dense_below=0), progress=False, workers=1)
    assert ds.summary["windows"] == 1 and ds.summary["shorter_than_window"] == 0
    (tmp_path / "one.bvh").write_text(make_bvh_text(7, frames=round(2.9 * fps), frame_time=frame_time, seed=2))
    with pytest.raises(InputError, match=r"no take holds one window \(30 frames = 3 s at 10 fps; the longest has 29"):
        prepare([tmp_path], PrepareConfig(split="none", dense_below=0), progress=False, workers=1)


@pytest.mark.parametrize("frames, cfg", [(1, {}), (120, {"fps": 0.001}), (120, {"window": 10_000})])
def test_data_of_no_window_is_refused_before_anything_is_written(tmp_path, frames, cfg):
    """A one-frame take or --fps 0.001 made a traceback; --window 10000 wrote a dataset of no windows."""
    from tests.synthetic import make_bvh_text

    (tmp_path / "one.bvh").write_text(make_bvh_text(7, frames=frames, frame_time=1 / 30, seed=2))
    with pytest.raises(InputError, match="no take holds one window"):
        prepare([tmp_path], PrepareConfig(split="none", **cfg), progress=False, workers=1)


def test_dense_default_only_below_the_threshold(folder):
    """12 clips: ~20 sparse windows, so dense windows by default; a low threshold keeps them sparse."""
    sparse = prepare([folder], PrepareConfig(**BY_FILE), progress=False, workers=1)
    auto = prepare([folder], PrepareConfig(split="files"), progress=False, workers=1)
    explicit = prepare([folder], PrepareConfig(split="files", source_stride=1), progress=False, workers=1)
    assert auto.summary["dense_auto"] and not explicit.summary["dense_auto"]
    for k in explicit.arrays:
        np.testing.assert_array_equal(auto.arrays[k], explicit.arrays[k])
    low = prepare([folder], PrepareConfig(split="files", dense_below=sparse.summary["windows"]), progress=False,
                  workers=1)
    assert not low.summary["dense_auto"] and low.summary["windows"] == sparse.summary["windows"]


def test_spec_from_another_dataset_counts_out_of_range_values(ds, tmp_path):
    """Encoding new data with a given spec keeps its scaling; values beyond it are kept and counted."""
    from tests.synthetic import make_skeleton, make_values

    skel = make_skeleton(9, channels=3, orders="ZXY", seed=SKELETON_SEED)
    values = make_values(skel, 150, 1 / 30, amplitude=90.0, seed=3)  # wider swings than the fit data
    (tmp_path / "wide.bvh").write_text(format_text(skel, values, 1 / 30))
    new = prepare([tmp_path], PrepareConfig(), spec=ds.spec, progress=False, workers=1)
    assert new.spec is ds.spec
    x = new.frames
    oor = new.summary["out_of_range"]
    assert oor["values"] == int((np.abs(x) > 1 + 1e-6).sum()) > 0 and oor["of"] == x.size
    assert np.isclose(oor["max_abs"], np.abs(x).max()) and sum(oor["channels"].values()) <= oor["values"]
    assert "outside the model's range" in format_summary(new)
    assert ds.summary["out_of_range"] is None  # a spec fitted on the data itself: its train split fits
    with pytest.raises(ValueError, match="the given feature spec is euler at 10 fps"):
        prepare([tmp_path], PrepareConfig(fps=30.0), spec=ds.spec, progress=False, workers=1)


def test_files_without_win_test_keep_their_by_file_split(ds, tmp_path):
    """Datasets written before the time split have no ``win_test``: the split comes from file_test."""
    old = MotionDataset(spec=ds.spec, config=ds.config, files=ds.files,
                        arrays={k: v for k, v in ds.arrays.items() if k != "win_test"}, summary=ds.summary)
    for split in ("train", "test", "all"):
        np.testing.assert_array_equal(old.window_indices(split), ds.window_indices(split))
