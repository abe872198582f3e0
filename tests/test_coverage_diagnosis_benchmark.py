"""benchmarks/coverage_diagnosis.py: coverage per content and style label of the reference windows."""
from __future__ import annotations

import numpy as np
import pytest

from benchmarks.coverage_diagnosis import by_label, labels_of, root_modes
from dcmm.evaluate import real_sets
from tests.tinydata import tiny_dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    ds = tiny_dataset(tmp_path_factory.mktemp("tiny"), n=30)
    return ds, real_sets(ds, 40, 0, 1)


def test_the_reference_windows_ids_are_its_windows(tiny):
    ds, real = tiny
    assert np.array_equal(ds.windows(real.ref_ids), real.ref)
    assert set(labels_of(ds, real.ref_ids)) <= {"walk", "run", "wave"}  # the tiny takes' labels


def test_copies_cover_every_label_and_distant_clips_none(tiny):
    ds, real = tiny
    rows = by_label(ds, real, labels_of(ds, real.ref_ids), {"copies": real.ref, "far": real.ref + 100.0})
    assert sum(r["ref_share"] for r in rows) == pytest.approx(1.0)
    assert 0 < sum(r["train_share"] for r in rows) <= 1.0 + 1e-9  # labels with no reference window are left out
    assert [r["ref_share"] for r in rows] == sorted((r["ref_share"] for r in rows), reverse=True)
    assert all(r["coverage"] == {"copies": 1.0, "far": 0.0} for r in rows)


def test_style_labels_are_the_takes_second_name_part(tiny):
    ds, real = tiny
    styles = labels_of(ds, real.ref_ids, "style")
    assert set(styles) == {"normal"}  # the tiny takes are all ``*_{content}_normal_{id}.bvh``
    rows = by_label(ds, real, styles, {"copies": real.ref, "far": real.ref + 100.0}, "style")
    assert [(r["style"], r["ref_share"], r["coverage"]) for r in rows] == [("normal", 1.0, {"copies": 1.0, "far": 0.0})]
    assert rows[0]["train_share"] == pytest.approx(1.0)


def test_root_modes_need_turning_and_running_takes(tiny):
    ds, real = tiny
    # the tiny set has no "walk-turn-*" takes
    assert root_modes(ds, real, labels_of(ds, real.ref_ids), {"copies": real.ref}) == []
