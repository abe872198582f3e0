"""Metric functions on golden cases: values known by construction or computed by hand."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dcmm import metrics


@pytest.fixture
def feats():
    rng = np.random.default_rng(0)
    return rng.standard_normal((400, 6)) @ rng.standard_normal((6, 6))


def test_frechet_identical_sets_is_zero(feats):
    assert metrics.frechet_distance(feats, feats) == pytest.approx(0.0, abs=1e-6)


def test_frechet_known_shift(feats):
    shift = np.array([3.0, -1.0, 0.5, 0.0, 2.0, 0.0])  # same covariance: FD = |shift|^2
    assert metrics.frechet_distance(feats, feats + shift) == pytest.approx(float(shift @ shift), rel=1e-6)


def test_frechet_terms_separate_a_shift_from_a_scale(feats):
    shift = np.linspace(-1, 1, feats.shape[1])
    means, cov = metrics.frechet_terms(feats, 2 * feats + shift)
    assert means == pytest.approx(float((feats.mean(0) + shift) @ (feats.mean(0) + shift)), rel=1e-6)
    assert cov == pytest.approx(metrics.frechet_distance(feats, 2 * feats - feats.mean(0)), rel=1e-6)  # same means
    assert metrics.frechet_terms(feats, feats + shift)[1] == pytest.approx(0.0, abs=1e-6)


def test_frechet_known_scale(feats):
    # b = 2a: S_b = 4 S_a, (S_a S_b)^(1/2) = 2 S_a, so FD = |mu_a|^2 + tr(S_a)
    cov = np.cov(feats, rowvar=False)
    expect = float(np.sum(feats.mean(0) ** 2) + np.trace(cov))
    assert metrics.frechet_distance(feats, 2 * feats) == pytest.approx(expect, rel=1e-6)


def test_mean_pairwise_distance_by_hand():
    x = np.array([[0.0], [1.0], [3.0]])  # pairs: 1, 3, 2
    assert metrics.mean_pairwise_distance(x) == pytest.approx(2.0)


def test_duplicate_rate_and_support():
    rng = np.random.default_rng(0)
    apart = np.arange(20, dtype=float)[:, None] * 10.0  # every pair >= 10 apart
    assert metrics.duplicate_rate(apart, 20, threshold=1.0, trials=5, rng=rng) == 0.0
    with_twin = np.concatenate([apart, apart[:1] + 0.1])
    assert metrics.duplicate_rate(with_twin, 21, threshold=1.0, trials=5, rng=rng) == 1.0
    with pytest.raises(ValueError):
        metrics.duplicate_rate(apart, 21, 1.0, 1, rng)
    assert metrics.support_estimate({10: 0.1, 20: 0.6, 40: 0.9}) == (400, True)
    assert metrics.support_estimate({10: 0.0, 20: 0.1}) == (400, False)


def test_birthday_rate_matches_theory_for_a_uniform_finite_support():
    # 100 distinct points, sampled WITH repeats by drawing from a pool holding each point 10 times:
    # P(duplicate) in a batch of s from N = 100 values is about 1 - exp(-s^2 / 2N): 0.5 near s = 12.
    pool = np.repeat(np.arange(100, dtype=float)[:, None] * 10.0, 10, axis=0)
    rng = np.random.default_rng(1)
    r5 = metrics.duplicate_rate(pool, 5, 1.0, 200, rng)
    r30 = metrics.duplicate_rate(pool, 30, 1.0, 200, rng)
    assert r5 < 0.25 and r30 > 0.9


def _q(axis, deg):
    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_quat()


def test_l2q_by_hand_and_sign_invariance():
    gt = np.tile(_q([0, 0, 1], 0), (1, 2, 3, 1))  # (B=1, T=2, J=3, 4) identity
    assert metrics.l2q(gt, gt) == 0.0
    assert metrics.l2q(gt, -gt) == 0.0  # q and -q are one rotation
    pred = gt.copy()
    pred[0, :, 1] = _q([0, 0, 1], 60)  # one joint off by 60 degrees: |q - 1| = 2 sin(15 deg)
    assert metrics.l2q(gt, pred) == pytest.approx(2 * np.sin(np.radians(15)), rel=1e-9)


def test_l2p_by_hand():
    gt = np.zeros((2, 3, 4, 3))
    pred = gt.copy()
    pred[..., 0, 1] = 1.0  # one coordinate off by 1 cm, std 2 there: 0.5 per frame
    mean, std = np.zeros((4, 3)), np.ones((4, 3))
    std[0, 1] = 2.0
    assert metrics.l2p(gt, pred, mean, std) == pytest.approx(0.5)
    assert metrics.l2p(gt, gt + 5.0, mean + 5.0, std) == pytest.approx(metrics.l2p(gt, gt + 5.0, mean, std))


def test_npss_identical_zero_and_grows_with_spectral_change():
    t = np.arange(32)
    # cosines: the reference code keeps the real part of the Fourier coefficients only
    slow = np.cos(2 * np.pi * t / 32)[None, :, None] + 2.0
    fast = np.cos(2 * np.pi * 6 * t / 32)[None, :, None] + 2.0
    assert metrics.npss(slow, slow) == pytest.approx(0.0, abs=1e-12)
    assert metrics.npss(slow, 1.1 * slow) == pytest.approx(0.0, abs=1e-12)  # normalised: blind to scale
    # By hand (powers in units of 32^2): DC 4, and 1/4 in bins 1 and 31 (slow) or 6 and 26 (fast); the
    # normalised cumulative spectra differ by 0.25 / 4.5 in bins 1-5 and 26-30, so the EMD is 10 * 0.25 / 4.5.
    total = 4.0 + 0.25 + 0.25
    assert metrics.npss(slow, fast) == pytest.approx(10 * 0.25 / total, rel=1e-9)


def test_slerp_baseline_hand_computed():
    T, J = 5, 2
    lrot = np.tile(_q([0, 0, 1], 0), (T, J, 1))
    lrot[4, 1] = _q([0, 0, 1], 90)  # joint 1 turns 90 degrees about z between keys 0 and 4
    root = np.zeros((T, 3))
    root[4] = [8.0, 0.0, 4.0]
    noise = np.random.default_rng(0).standard_normal((T, J, 4))
    lrot[1:4] = noise[1:4] / np.linalg.norm(noise[1:4], axis=-1, keepdims=True)  # in-between frames: unknown
    r, p = metrics.slerp_inbetween(lrot, root, [0, 4])
    for t, deg in enumerate([0, 22.5, 45, 67.5, 90]):
        assert np.allclose(np.abs(r[t, 1] @ _q([0, 0, 1], deg)), 1.0, atol=1e-9)
        assert np.allclose(np.abs(r[t, 0] @ _q([0, 0, 1], 0)), 1.0, atol=1e-9)
    assert np.allclose(p[2], [4.0, 0.0, 2.0]) and np.allclose(p[1], [2.0, 0.0, 1.0])


def test_zero_velocity_baseline_holds_each_key():
    T = 7
    lrot = np.random.default_rng(0).standard_normal((T, 3, 4))
    root = np.arange(T * 3, dtype=float).reshape(T, 3)
    r, p = metrics.zero_velocity_inbetween(lrot, root, [0, 3, 6])
    assert np.array_equal(r[:3], np.repeat(lrot[:1], 3, 0)) and np.array_equal(r[3:6], np.repeat(lrot[3:4], 3, 0))
    assert np.array_equal(r[6], lrot[6]) and np.array_equal(p[4], root[3])


def test_remove_quat_discontinuities():
    q = np.tile(_q([1, 0, 0], 10), (1, 4, 1, 1))
    q[0, 2] *= -1
    out = metrics.remove_quat_discontinuities(q)
    assert np.allclose(out, np.tile(_q([1, 0, 0], 10), (1, 4, 1, 1)))


def test_npss_ignores_features_without_power():
    t = np.arange(16)
    x = np.stack([np.cos(2 * np.pi * t / 16) + 2.0, np.zeros(16)], axis=-1)[None]  # 2nd feature: always 0
    assert metrics.npss(x, x) == 0.0
    y = x.copy()
    y[0, :, 0] = np.cos(2 * np.pi * 3 * t / 16) + 2.0
    assert np.isfinite(metrics.npss(x, y)) and metrics.npss(x, y) > 0
