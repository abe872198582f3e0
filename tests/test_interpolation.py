"""Interpolated clips finished as transitions are (dcmm.interpolation): edges, low-pass, planted feet,
each of them off on request, on the tiny random generator of tests/test_edit.py."""
from __future__ import annotations

import numpy as np
import torch

from dcmm.cli import main
from dcmm.evaluate import foot_sliding_fraction, joint_motion_stats
from dcmm.generate import save_latent, write_motion
from dcmm.interpolation import RAW, FinishConfig, finish_clip, interpolate
from dcmm.io.bvh import read_bvh
from dcmm.modelfile import save_model
from dcmm.paths import interpolate as generated
from tests.test_edit import G, T, latent, spec  # noqa: F401  (the tiny seeded generator and its fixtures)
from tests.test_transition import ankle_drift_cm, every_channel, standing_then_swaying


def jerk(spec, x: np.ndarray) -> float:
    return joint_motion_stats(spec, x[None])[1]


def test_finishing_lowers_the_jerk_of_a_jerky_clip(G, spec):  # noqa: F811
    x = generated(G, latent(1), latent(2), 0.5).astype(np.float64)
    jerky = x + np.random.default_rng(0).normal(0.0, 0.05, x.shape)  # a shaking clip
    assert jerk(spec, finish_clip(spec, jerky)) < 0.5 * jerk(spec, jerky)
    assert jerk(spec, finish_clip(spec, jerky, FinishConfig(edge=0, pin_feet=False))) < 0.5 * jerk(spec, jerky)


def test_edge_repair_replaces_only_the_end_frames(G, spec):  # noqa: F811
    x = generated(G, latent(1), latent(2), 0.5).astype(np.float64)
    y = finish_clip(spec, x, FinishConfig(edge=3, smooth=0.0, pin_feet=False))
    np.testing.assert_array_equal(y[3:T - 3], x[3:T - 3])  # the middle plays as generated
    np.testing.assert_allclose(y[0], x[3] - 3 * (x[4] - x[3]))  # the ends: constant velocity of the frames next
    np.testing.assert_allclose(y[T - 1], x[T - 4] + 3 * (x[T - 4] - x[T - 5]))
    assert not np.allclose(y[[0, T - 1]], x[[0, T - 1]])


def test_planted_feet_are_pinned_and_only_the_legs_move(spec):  # noqa: F811
    full = every_channel(spec)
    _, x, _ = standing_then_swaying(full, T - 5, 4)  # the root sways, both feet slide with it
    assert ankle_drift_cm(full, x, 0) > 25.0 and foot_sliding_fraction(full, x[None]) > 0.5
    y = finish_clip(full, x, FinishConfig(edge=0, smooth=0.0))
    assert ankle_drift_cm(full, y, 0) < 1.0 and foot_sliding_fraction(full, y[None]) == 0.0
    legs = [i for i, n in enumerate(full.names) if n.split(".")[0] in ("UpperLeg_L", "LowerLeg_L", "Foot_L",
                                                                     "UpperLeg_R", "LowerLeg_R", "Foot_R")]
    others = np.setdiff1d(np.arange(full.dim), legs)
    np.testing.assert_array_equal(y[:, others], x[:, others])
    np.testing.assert_array_equal(finish_clip(full, x, FinishConfig(edge=0, smooth=0.0, pin_feet=False)), x)


def test_raw_is_the_generated_clip_and_the_default_is_not(G, spec):  # noqa: F811
    z0, z1 = latent(1), latent(2)
    x = generated(G, z0, z1, 0.3)
    np.testing.assert_array_equal(interpolate(G, spec, z0, z1, 0.3, cfg=RAW), x)
    y = interpolate(G, spec, z0, z1, 0.3)
    np.testing.assert_array_equal(y, finish_clip(spec, x))
    assert y.shape == x.shape and not np.allclose(y, x, atol=1e-3)


def test_cli_interpolate_finishes_by_default_and_flags_turn_it_off(G, spec, tmp_path, capsys):  # noqa: F811
    model = tmp_path / "tiny.safetensors"
    save_model(model, "dcmm", G, spec, {"steps": 0})
    save_latent(tmp_path / "a.latent.json", latent(1))
    save_latent(tmp_path / "b.latent.json", latent(2))
    x = generated(G, latent(1), latent(2), 0.4)
    for name, flags, clip in (("raw", ["--edge", "0", "--smooth", "0", "--free-feet"], x),
                              ("default", [], finish_clip(spec, x))):
        out = tmp_path / f"{name}.bvh"
        argv = ["interpolate", str(tmp_path / "a.latent.json"), str(tmp_path / "b.latent.json"), "--t", "0.4",
                *flags, "--model", str(model), "--out", str(out)]
        with torch.no_grad():
            assert main(argv) == 0, capsys.readouterr().err
        write_motion(tmp_path / f"{name}_want.bvh", spec, clip)
        assert out.read_text() == (tmp_path / f"{name}_want.bvh").read_text()
    assert read_bvh(tmp_path / "raw.bvh").values.shape == read_bvh(tmp_path / "default.bvh").values.shape
    assert (tmp_path / "raw.bvh").read_text() != (tmp_path / "default.bvh").read_text()
