"""scripts/ship_model.py: a chosen snapshot is shipped with the replaced model's row, and the steps and
hours count every run the model came from (without the idle gaps between resumed sittings)."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from dcmm.modelfile import load_model
from tests.tinydata import tiny_dataset

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ship():
    spec = importlib.util.spec_from_file_location("ship_model", ROOT / "scripts" / "ship_model.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _log(path: Path, times: list[float], first_step: int = 100) -> Path:
    path.write_text("".join(json.dumps({"step": first_step + 100 * i, "time": t}) + "\n" for i, t in enumerate(times)))
    return path


def test_wall_hours_leave_out_the_gaps_between_sittings(ship, tmp_path):
    log = _log(tmp_path / "train.log", [0, 30, 60, 90, 90 + 86400, 90 + 86400 + 60])  # a day between two sittings
    hours, step = ship.log_summary(log)
    assert hours == pytest.approx(150 / 3600)
    assert step == 600
    hours, step = ship.log_summary(log, until=300)  # a snapshot of step 300: the run's later lines do not count
    assert hours == pytest.approx(60 / 3600)
    assert step == 300


def test_a_snapshot_ships_with_the_replaced_models_row_and_the_steps_of_every_run(ship, tmp_path, monkeypatch):
    from dcmm.cli import main

    ds = tiny_dataset(tmp_path / "tiny")
    data = tmp_path / "ds.safetensors"
    ds.save(data)
    run = tmp_path / "run"
    args = ["train", "--data", str(data), "--out", str(run), "--preview-every", "0", "--g-widths", "16", "16", "8",
            "8", "8", "--d-widths", "8", "8", "--ckpt-every", "2"]
    assert main(args + ["--steps", "2"]) == 0
    snapshot = tmp_path / "snap-2.safetensors"
    snapshot.write_bytes((run / "model.safetensors").read_bytes())
    assert main(args + ["--steps", "4", "--resume"]) == 0  # the run goes on past the snapshot
    previous = tmp_path / "pretrained" / "default.safetensors"
    previous.parent.mkdir()
    previous.write_bytes((run / "model.safetensors").read_bytes())  # the model being replaced
    (tmp_path / "prior").mkdir()  # the run this one started from: its log ends at step 1100, its checkpoint at 4
    prior = _log(tmp_path / "prior" / "train.log", [0, 3600], first_step=1000)
    (tmp_path / "prior" / "checkpoint.safetensors").write_bytes((run / "checkpoint.safetensors").read_bytes())
    history = tmp_path / "history.md"
    history.write_text("## Training history\n\nmade in a test\n")
    monkeypatch.setattr(ship, "DEFAULT_MODEL", previous)
    monkeypatch.setattr(ship, "ROOT", tmp_path)
    monkeypatch.setattr(sys, "argv", ["ship_model.py", "--run", str(run), "--data", str(data), "--n", "8",
                                      "--model", str(snapshot), "--prior", str(prior), "--history", str(history)])
    ship.main()
    shipped = load_model(previous)
    assert shipped.info["steps"] == 2 and shipped.info["steps_total"] == 2 + 4  # the prior's exact step
    sets = [row["set"] for row in shipped.info["quality"]]
    assert "previous default (4 steps)" in sets and "generated (raw, no EMA)" not in sets  # the raw G is 4's
    card = (previous.parent / "MODEL_CARD.md").read_text()
    assert "6 in all (2 in the last run)" in card and "made in a test" in card
    assert (tmp_path / "checkpoints" / "run" / "checkpoint.safetensors").exists()
