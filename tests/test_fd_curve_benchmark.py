"""benchmarks/fd_curve.py: merging earlier results files into one curve."""
from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.fd_curve import merged_results


def _write(path, models, seeds=(0, 1, 2), n=1000, fd=1.0):
    rows = [{"model": m, "steps": i, "arch": "a", "rows": [], "summary": {"fd": {"mean": fd, "spread": 0.0}}}
            for i, m in enumerate(models)]
    path.write_text(json.dumps({"results": rows, "provenance": {"seeds": {"seeds": list(seeds), "n": n}}}))
    return str(path)


def test_later_files_win_and_remeasured_models_are_left_out(tmp_path):
    a = _write(tmp_path / "a.json", ["m1", "m2", "m3"], fd=1.0)
    b = _write(tmp_path / "b.json", ["m2"], fd=2.0)
    rows = merged_results([a, b], [0, 1, 2], 1000, skip={"m3"})
    assert sorted(r["model"] for r in rows) == ["m1", "m2"]
    assert next(r for r in rows if r["model"] == "m2")["summary"]["fd"]["mean"] == 2.0


@pytest.mark.parametrize("seeds,n", [((0, 1), 1000), ((0, 1, 2), 500)])
def test_files_of_other_seeds_or_sizes_are_refused(tmp_path, seeds, n):
    a = _write(tmp_path / "a.json", ["m1"], seeds=seeds, n=n)
    with pytest.raises(SystemExit, match="do not compare"):
        merged_results([a], [0, 1, 2], 1000, skip=set())


class _Split:
    """A dataset stand-in: 40 test windows, and 40 training windows that are the test windows
    shifted by ``offset`` (0: copies of them)."""

    def __init__(self, offset: float):
        rng = np.random.default_rng(0)
        self.test = rng.standard_normal((40, 4, 3)).astype(np.float32)
        self.offset = offset

    def window_indices(self, split: str) -> np.ndarray:
        return np.arange(40) if split == "test" else np.arange(40, 80)

    def windows(self, ids) -> np.ndarray:
        ids = np.asarray(ids)
        return np.where((ids >= 40)[:, None, None], self.test[ids % 40] + self.offset, self.test[ids % 40])


@pytest.mark.parametrize("offset,expected", [(0.0, 1.0), (100.0, 0.0)])
def test_the_coverage_ceiling_is_that_of_training_windows(offset, expected):
    from benchmarks.fd_curve import training_coverage

    # copies of the reference windows cover all of them; windows far from every one cover none
    assert training_coverage(_Split(offset), n=40, seed=0) == expected


def test_the_fd_ceiling_is_that_of_the_same_training_windows():
    from benchmarks.fd_curve import training_fd

    flat = lambda x: x.reshape(len(x), -1).astype(np.float64)  # noqa: E731 - features: the windows themselves
    near, far = (training_fd(_Split(offset), n=40, seed=0, features=flat) for offset in (0.0, 3.0))
    # a shift of 3 in each of 12 channels moves the mean by 108 squared units and no covariance
    assert 100 < far - near < 116


def test_each_training_setting_gets_its_own_line():
    from types import SimpleNamespace

    from benchmarks.fd_curve import run_position

    def model(**cfg):
        return SimpleNamespace(info={"steps": 7, "train_config": {"d_widths": [8, 8], "lr": 2e-5, **cfg}},
                               net=SimpleNamespace(cfg=SimpleNamespace(widths=(16, 8), smooth=0.45)))
    steps, plain = run_position(model())
    assert steps == 7 and plain == "G 16/8, D 8/8, sigma 0.45"
    assert run_position(model(lr_d=8e-5))[1] == "G 16/8, D 8/8, D lr 8e-05 (G 2e-05), sigma 0.45"
    assert run_position(model(lr_d=1.6e-4))[1] != run_position(model(lr_d=8e-5))[1]
    assert run_position(model(foot_weight=0.5, mbstd_group=4))[1] == (
        "G 16/8, D 8/8, foot 0.5, minibatch-std groups of 4, sigma 0.45")
    assert run_position(model(imle_weight=10.0, lr_d=8e-5))[1] == "G 16/8, D 8/8, IMLE 10, D lr 8e-05 (G 2e-05), sigma 0.45"
    assert run_position(model(imle_weight=30.0, imle_pool=4096, imle_refresh=256))[1] == (
        "G 16/8, D 8/8, IMLE 30 (pool 4096 kept, 256 redrawn), sigma 0.45")
    assert run_position(model(imle_weight=30.0, imle_pool=256, imle_refresh=0))[1] == "G 16/8, D 8/8, IMLE 30, sigma 0.45"
