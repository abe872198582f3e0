"""One BVH take to a trained model and samples, through the command line as a new user runs it."""
from __future__ import annotations

import json
import subprocess
import sys
import zipfile

import pytest

from dcmm.io.bvh import read_bvh
from tests.conftest import real_members
from tests.synthetic import make_bvh_text

CLI = [sys.executable, "-m", "dcmm.cli"]


def _run(*args) -> subprocess.CompletedProcess:
    r = subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return r


def test_one_generated_take_prepares_trains_and_samples(tmp_path):
    """A single 40 s take of a 23-joint non-human rig at 120 fps (XYZ channel order)."""
    take = tmp_path / "crab_take.bvh"
    take.write_text(make_bvh_text(23, frames=4800, frame_time=1 / 120, orders="XYZ", seed=11, motion_seed=4))
    source = read_bvh(take)
    data = tmp_path / "take.safetensors"
    r = _run("prepare", take, "--out", data, "--quiet")
    assert "split: by time inside files" in r.stdout and "chosen automatically for 1 files" in r.stdout
    assert "dense windows (every source frame) chosen" in r.stdout
    r = _run("train", "--data", data, "--out", tmp_path / "run", "--dry-run")
    assert "trained to step 4" in r.stdout and "quality on this data's test split" in r.stdout
    facts = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert facts["steps"] == 4 and facts["windows_test"] > 0
    assert [row["set"] for row in facts["quality"]][:2] == ["generated", "real test windows"]
    assert (tmp_path / "run" / "samples" / "index.html").exists()
    _run("sample", "--model", tmp_path / "run" / "model.safetensors", "--n", 2, "--out", tmp_path / "s")
    clips = sorted((tmp_path / "s").glob("*.bvh"))
    assert len(clips) == 2
    out = read_bvh(clips[0])
    assert out.skeleton.names == source.skeleton.names and out.num_frames == 30  # the rig's own joints, 3 s at 10 fps


def test_one_real_file_fine_tunes_the_shipped_model(real_zip, tmp_path):
    from dcmm.modelfile import DEFAULT_MODEL

    with zipfile.ZipFile(real_zip) as zf:
        member = max(real_members(real_zip), key=lambda m: zf.getinfo(m).file_size)  # the longest take
        (tmp_path / "one.bvh").write_bytes(zf.read(member))
    data = tmp_path / "one.safetensors"
    r = _run("prepare", tmp_path / "one.bvh", "--out", data, "--spec-from", DEFAULT_MODEL, "--quiet")
    assert "training windows; below" in r.stdout  # one short file: the warning
    r = _run("train", "--data", data, "--out", tmp_path / "run", "--init-from", DEFAULT_MODEL, "--dry-run")
    assert "trained to step 4" in r.stdout
    cfg = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert cfg["steps"] == 4
    # data prepared with its own spec is refused, with the fix in the message
    own = tmp_path / "own.safetensors"
    _run("prepare", tmp_path / "one.bvh", "--out", own, "--quiet")
    r = subprocess.run(CLI + ["train", "--data", str(own), "--out", str(tmp_path / "x"), "--init-from",
                              str(DEFAULT_MODEL), "--dry-run"], capture_output=True, text=True)
    assert r.returncode == 2 and "--spec-from" in r.stderr
    with pytest.raises(AssertionError):  # a contradicting flag is an error, not silently overridden
        _run("prepare", tmp_path / "one.bvh", "--out", own, "--spec-from", DEFAULT_MODEL, "--fps", "30")
