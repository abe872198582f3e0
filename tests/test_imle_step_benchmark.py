"""benchmarks/imle_step.py: the step's cost with the nearest-sample pull, next to the step without it."""
from __future__ import annotations

import json

from benchmarks.imle_step import main
from tests.tinydata import tiny_dataset


def test_it_times_each_pool_fresh_and_kept_against_the_step_without_the_pull(tmp_path):
    ds = tiny_dataset(tmp_path / "tiny")
    data = tmp_path / "ds.safetensors"
    ds.save(data)
    out = tmp_path / "imle_step.json"
    assert main(["--data", str(data), "--checkpoint", "", "--pools", "16", "64", "--kept", "64:16", "--steps", "1", "--rounds", "1",
                 "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    assert [r["variant"] for r in rows] == ["without the pull", "IMLE, pool 16", "IMLE, pool 64",
                                           "IMLE, pool 64 kept, 16 redrawn per step"]
    assert rows[0]["ratio"] == 1.0 and all(r["ms_per_step"] > 0 and len(r["runs"]) == 1 for r in rows)
    reach = [r["nearest_distance"] for r in rows]
    assert reach[0] is None and all(d > 0 for d in reach[1:])
    assert reach[2] <= reach[1]  # the same start, four times the pool: a nearer pick (deterministic draws)
