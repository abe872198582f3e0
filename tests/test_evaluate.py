"""Quality metrics on golden cases, and `dcmm evaluate` end to end on a tiny model."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from dcmm.evaluate import FootConfig, coverage, foot_sliding_fraction, nearest_distances
from dcmm.features import encode_motion
from dcmm.io.bvh import Motion
from dcmm.modelfile import save_model
from dcmm.models import Generator, GeneratorConfig
from tests.tinydata import tiny_dataset, tiny_skeleton


def test_nearest_distances_golden():
    a = 20.0 * np.random.default_rng(0).standard_normal((20, 5, 3))  # windows far apart (typical distance ~110)
    assert np.allclose(nearest_distances(a, a), 0.0, atol=1e-5)
    shifted = a + np.array([3.0, 0, 0])  # every element moved by 3 along one axis: distance 3 * sqrt(5)
    far = nearest_distances(shifted, a)
    assert np.allclose(far, 3.0 * np.sqrt(5.0), atol=1e-4)  # each one's nearest is its own source
    b = np.stack([a[0], a[0] + 0.5])
    assert np.allclose(nearest_distances(b, b, exclude_self=True), 0.5 * np.sqrt(15), atol=1e-5)


def test_coverage_golden():
    a = np.random.default_rng(1).standard_normal((50, 4))
    assert coverage(a, a) == 1.0  # every window has itself at distance 0
    assert coverage(a + 100.0, a) == 0.0


def _standing_clip(ds, drift_cm_s: float) -> np.ndarray:
    """(1, T, C) features of the tiny skeleton standing with both feet on the floor while the root
    glides forward at ``drift_cm_s``: the feet are planted (low) and move at the root's speed."""
    sk, fps = tiny_skeleton(), ds.spec.fps
    values = np.zeros((30, sk.num_channels))
    values[:, 1] = 85.0  # legs are 80 cm: ankles 5 cm above the floor, toes on it
    values[:, 0] = np.arange(30) * drift_cm_s / fps
    x, _ = encode_motion(ds.spec, Motion(skeleton=sk, frame_time=1.0 / fps, values=values))
    return x[None].astype(np.float32)


def test_foot_sliding_counts_planted_feet_that_move(tmp_path):
    ds = tiny_dataset(tmp_path)
    slide = FootConfig().slide_speed  # 15 cm/s; contacts end at 60 cm/s (CleanupConfig.contact_speed)
    assert foot_sliding_fraction(ds.spec, _standing_clip(ds, 0.0)) == 0.0  # planted and still
    assert foot_sliding_fraction(ds.spec, _standing_clip(ds, slide / 3)) == 0.0  # below the threshold
    assert foot_sliding_fraction(ds.spec, _standing_clip(ds, 2 * slide)) == 1.0  # planted, skating
    assert foot_sliding_fraction(ds.spec, _standing_clip(ds, 100.0)) == 0.0  # too fast to be a contact


def _tiny_model(tmp_path, ds):
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=8, pose_dim=ds.spec.dim, widths=(16, 16, 8, 8, 8)))
    save_model(tmp_path / "m.safetensors", "dcmm", G, ds.spec, {"steps": 0})
    return G


def test_cli_evaluate(tmp_path):
    ds = tiny_dataset(tmp_path)
    ds.save(tmp_path / "ds.safetensors")
    _tiny_model(tmp_path, ds)
    r = subprocess.run([sys.executable, "-m", "dcmm.cli", "evaluate", "--model", str(tmp_path / "m.safetensors"),
                        "--data", str(tmp_path / "ds.safetensors"), "--out", str(tmp_path / "ev"), "--n", "20",
                        "--quick", "--queries", "2", "--inbetween-windows", "2", "--train-subsample", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert [row["set"] for row in res["rows"]] == ["generated", "real test windows", "real training windows (other takes)",
                                                  "gaussian noise"]
    assert set(res["provenance"]["data"]) == {str(tmp_path / "ds.safetensors"), str(tmp_path / "m.safetensors")}
    assert all(np.isfinite(row["fd"]) for row in res["rows"])  # an encoder was trained for this layout
    assert (tmp_path / "ev" / "encoder" / "model.safetensors").exists()
    real = res["rows"][1]
    assert real["fd"] < res["rows"][3]["fd"] and res["rows"][2]["fd"] < res["rows"][3]["fd"]  # nearer than noise
    assert res["rows"][2]["nn_train"] is None and np.isfinite(res["rows"][2]["coverage"])  # its own windows: null
    assert "NaN" not in (tmp_path / "ev" / "metrics.json").read_text()  # strict JSON: jq and JSON.parse read it
    methods = {s["method"] for s in res["keypose"]["summary"]}
    assert methods == {"dcmm (precise, default)", "dcmm (fast, no detail code)", "dcmm (paper CMA-ES)", "retrieval"}
    assert all(np.isfinite(g["scores"][m]["npss"]) for g in res["inbetween"]["gaps"].values() for m in g["scores"])
    gaps = res["inbetween"]["gaps"]
    assert set(gaps) == {"5", "10", "15", "29"}
    assert set(gaps["5"]["scores"]) == {"dcmm", "dcmm + warp", "slerp", "zero-velocity"}
    assert gaps["29"]["key_frames"] == [0, 29]
    for g in gaps.values():  # the untrained generator misses the keys; the warp meets them (heading and root too)
        s = g["scores"]
        assert s["dcmm"]["l2q_keys"] > 0.05 and s["dcmm"]["l2p_keys"] > 0.05
        assert s["dcmm + warp"]["l2q_keys"] < 1e-6 and s["dcmm + warp"]["l2p_keys"] < 1e-6
        assert s["slerp"]["l2q_keys"] < 1e-9 and s["zero-velocity"]["l2p_keys"] < 1e-9  # the keys themselves
        assert s["dcmm + warp"]["warp_max_deg"] > 1.0
        assert s["dcmm + warp"]["l2q"] != s["dcmm"]["l2q"]  # the filled frames are warped too
    assert set(res["transition"]["rows"]) == {"dcmm transition (search, default)", "dcmm transition (paper)",
                                              "linear crossfade", "source clips"}
    assert all(np.isfinite(r["realism"]) for r in res["transition"]["rows"].values())
    report = (tmp_path / "ev" / "report.md").read_text()
    for title in ("Sample quality", "Support", "Key-pose search", "In-betweening", "Transitions"):
        assert f"## {title}" in report
    assert "L2Q at the key frames" in report and "| dcmm + warp | 0.000 | 0.000 | 0.000 | 0.000 |" in report
    for png in ("quality.png", "support.png", "inbetween.png"):
        assert (tmp_path / "ev" / png).stat().st_size > 1000
    assert "DCMM evaluation" in r.stdout


def test_evaluate_refuses_other_layouts_and_encoders(tmp_path):
    from dcmm.features import SkeletonMismatchError
    from dcmm.modelfile import ModelFileError, load_companion, load_model

    ds = tiny_dataset(tmp_path)
    _tiny_model(tmp_path, ds)
    with pytest.raises(ModelFileError, match="not a motion-encoder"):
        load_companion(tmp_path / "m.safetensors", "motion-encoder", ds.spec)
    other = tiny_dataset(tmp_path / "b", n=6)
    other.spec.hi = other.spec.hi + 1.0  # same skeleton, other scaling
    with pytest.raises(SkeletonMismatchError, match="scaling"):
        load_model(tmp_path / "m.safetensors").spec.check_layout(other.spec)


def test_slerp_inbetween_reproduces_real_linear_motion(tmp_path):
    """On a window whose root moves in a straight line at constant speed, SLERP's root is exact."""
    from dcmm import metrics

    root = np.stack([np.linspace(0, 29, 30), np.full(30, 90.0), np.zeros(30)], axis=1)
    lrot = np.tile([0.0, 0.0, 0.0, 1.0], (30, 3, 1))
    _, p = metrics.slerp_inbetween(lrot, root, [0, 10, 29])
    assert np.allclose(p, root)


def test_shift_threshold_and_support_pool(tmp_path):
    from dcmm.evaluate import birthday_test, real_support_pool, shift_threshold

    ds = tiny_dataset(tmp_path, source_stride=1)  # dense windows: every frame and phase
    tau = shift_threshold(ds)
    assert tau > 0
    pool = real_support_pool(ds)
    a = ds.arrays
    assert 0 < len(pool) <= len(ds.window_indices("test")) // 10  # one phase, one window a second
    # a pool of one clip repeated has duplicates at every size; distinct real windows have few
    twins = np.repeat(pool[:1], 40, axis=0)
    res = birthday_test({"twins": twins}, tau, (4, 8), trials=3)
    assert res["sets"]["twins"]["rates"] == {"4": 1.0, "8": 1.0} and res["sets"]["twins"]["support"] == 16
    assert a["win_offset"].max() > 0


def test_transition_section_ends_match_sources(tmp_path):
    from dcmm.evaluate import transition_section

    ds = tiny_dataset(tmp_path)
    G = _tiny_model(tmp_path, ds)
    tr = transition_section(G, ds.spec, n=4, seed=0, world=4, reference=ds.windows(ds.window_indices("test")))
    for row in tr["rows"].values():
        assert 0.0 <= row["foot_sliding"] <= 1.0 and row["peak_acceleration"] > 0 and row["realism"] > 0
    assert set(tr["rows"]) == {"dcmm transition (search, default)", "dcmm transition (paper)", "linear crossfade",
                               "source clips"}
    assert np.isnan(transition_section(G, ds.spec, n=2, seed=0, world=2)["rows"]["source clips"]["realism"])
    # the paper's transition starts on A's first frame and ends on B's last (frame t of G(z(s_t)))
    from dcmm.paths import transition
    from dcmm.generate import generate, sample_latents

    z = sample_latents(2, G.cfg.latent_dim, 3).numpy().astype(np.float64)
    a, b = generate(G, z)
    x = transition(G, z[0], z[1])
    assert np.allclose(x[0], a[0], atol=1e-5) and np.allclose(x[-1], b[-1], atol=1e-5)
    assert not np.allclose(x[-1], a[-1], atol=1e-3)  # and is not A throughout


def test_summarise_search_counts_degrees_and_centimetres_apart():
    from dcmm.evaluate import summarise_search

    nan = float("nan")
    rows = [  # a pose-key search, a joint-position-key search, and one with both kinds of key
        {"error": 0.005, "key_errors_deg": [0.5, 1.5], "key_errors_cm": [nan, nan], "key_frames": [3, 9], "iterations": 10,
         "evaluations": 20, "seconds": 1.0, "realism": 4.0, "latent_norm_raw": 7.0},
        {"error": 0.5, "key_errors_deg": [nan], "key_errors_cm": [3.0], "key_frames": [5], "iterations": 30,
         "evaluations": 40,
         "seconds": 3.0, "realism": 6.0, "latent_norm_raw": 9.0},
        {"error": 0.2, "key_errors_deg": [3.0, nan], "key_errors_cm": [nan, 5.0], "key_frames": [10, 4], "iterations": 20,
         "evaluations": 30, "seconds": 2.0, "realism": 5.0, "latent_norm_raw": 8.0},
    ]
    s = summarise_search(rows, tol=0.01)
    assert s["n"] == 3 and s["success_tol"] == pytest.approx(1 / 3)
    assert s["success_1deg"] == pytest.approx(1 / 2) and s["success_2deg"] == pytest.approx(1 / 2)  # 1 of 2 with poses
    assert s["key_error_deg_mean"] == pytest.approx((1.0 + 3.0) / 2)  # over the searches with pose keys
    assert s["key_error_cm_mean"] == pytest.approx(4.0)  # (3 + 5) / 2 over the searches with position keys
    assert s["seconds_median"] == 2.0 and s["iterations_median"] == 20
    assert s["in_order"] == pytest.approx(2 / 3)  # the third search's keys landed out of order
    assert s["realism_mean"] == pytest.approx(5.0) and s["latent_norm_raw_mean"] == pytest.approx(8.0)
    assert np.isnan(s["jerk_mean"])  # not recorded
