"""The small-data benchmark's own set-up code (benchmarks/smalldata.py): file subsets of a prepared
dataset, the generated take on another rig, the rows it accepts and the rows it keeps."""
import json

import numpy as np
import pytest

from benchmarks.smalldata import RIG, parse_runs, previous_rows, rig_take, subset
from tests.tinydata import tiny_dataset


def test_subset_keeps_the_files_windows_and_their_split(tmp_path):
    ds = tiny_dataset(tmp_path)
    a = ds.arrays
    keep = [int(np.flatnonzero(a["file_test"])[0]), 3, 5]  # a test file and two training files
    sub = subset(ds, keep)
    assert sub.files == [ds.files[i] for i in sorted(keep)]
    for split in ("train", "test"):
        mine = ds.window_indices(split)
        mine = mine[np.isin(a["seq_file"][a["win_seq"][mine]], keep)]
        np.testing.assert_array_equal(sub.windows(sub.window_indices(split)), ds.windows(mine))
    assert sub.summary["files_test"] == 1 and sub.summary["windows_test"] == len(sub.window_indices("test")) > 0


def test_the_generated_take_is_prepared_as_a_users_one_take():
    ds = rig_take(20.0)
    assert len(ds.spec.skeleton.names) == RIG["num_joints"] and ds.summary["split"] == "time"
    assert ds.summary["dense_auto"] and ds.summary["windows_test"] > 0 and ds.summary["windows_train"] > 0
    assert all(c[-3:] == ("Xrotation", "Yrotation", "Zrotation") for c in ds.spec.skeleton.channels)


def test_rows_are_checked_and_earlier_rows_kept(tmp_path):
    assert parse_runs("50-scratch, rig-scratch") == ["50-scratch", "rig-scratch"]
    with pytest.raises(SystemExit, match="rig-ft"):  # the shipped model cannot start another rig
        parse_runs("50-ft,rig-ft")
    out = tmp_path / "smalldata.json"
    assert previous_rows(out, "elderly")["results"] == {}
    out.write_text(json.dumps({"style": "elderly", "threads": 1, "results": {"1-ft": {"steps": 3}}}))
    assert previous_rows(out, "elderly")["results"] == {"1-ft": {"steps": 3}}
    with pytest.raises(SystemExit, match="style 'elderly'"):
        previous_rows(out, "angry")
