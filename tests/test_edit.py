"""Editing in the latent space: slerp, interpolation, transition, key-pose search, compose, CLI.

Everything runs on a tiny random generator (8-dim latent, a few channels per stage) over the tiny
synthetic dataset's feature layout; keys are frames of G(z_true), so a perfect solution exists.
"""
from __future__ import annotations

import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from dcmm.features import decode_normalised
from dcmm.generate import sample_latents, save_latent, write_motion
from dcmm.models import Generator, GeneratorConfig, project_latent
from dcmm.paths import interpolate, slerp, transition
from dcmm.search import Key, KeyObjective, SearchConfig, channel_weights, method_config, search_keys
from dcmm.timeline import compose, crossfade_concat
from tests.tinydata import tiny_dataset

N, T = 8, 30
FAST = dict(popsize=8, generations=40)  # small CMA-ES budget: enough to beat random latents clearly


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("tiny")).spec


@pytest.fixture(scope="module")
def G(spec):
    torch.manual_seed(0)
    return Generator(GeneratorConfig(latent_dim=N, frames=T, pose_dim=spec.dim, widths=(16, 16, 8, 8, 8))).eval()


def gen(G, z) -> np.ndarray:
    """(T, D) clip of one latent, or (B, T, D) of several."""
    z = np.asarray(z, float)
    with torch.no_grad():
        x = G(torch.tensor(np.atleast_2d(z), dtype=torch.float32)).numpy().astype(np.float64)
    return x[0] if z.ndim == 1 else x


def latent(seed: int) -> np.ndarray:
    return sample_latents(1, N, seed)[0].numpy().astype(np.float64)


@pytest.fixture(scope="module")
def z_true():
    return latent(3)


@pytest.fixture(scope="module")
def clip_true(G, z_true):
    return gen(G, z_true)


def random_error(G, spec, keys, n: int = 32) -> float:
    """Median objective of random latents: what a search must beat."""
    obj = KeyObjective(G, keys, channel_weights(spec, "normalised"), prior=0.0)
    with torch.no_grad():
        err = obj(sample_latents(n, N, seed=123))[0]
    return float(err.median())


# ---- slerp --------------------------------------------------------------------------------------


def _angle(a, b):
    """Angle between two vectors, accurate near 0 and pi (acos is not)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return 2 * math.atan2(np.linalg.norm(a - b), np.linalg.norm(a + b))


def test_slerp_ends_norm_and_midpoint():
    rng = np.random.default_rng(0)
    z0, z1 = rng.standard_normal(N), rng.standard_normal(N)
    z1 *= np.linalg.norm(z0) / np.linalg.norm(z1)  # equal norms
    np.testing.assert_allclose(slerp(z0, z1, 0.0), z0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(slerp(z0, z1, 1.0), z1, rtol=0, atol=1e-12)
    s = np.linspace(0, 1, 11)
    path = slerp(z0, z1, s)
    np.testing.assert_allclose(np.linalg.norm(path, axis=1), np.linalg.norm(z0), rtol=1e-12)
    mid = slerp(z0, z1, 0.5)
    theta = _angle(z0, z1)
    assert _angle(z0, mid) == pytest.approx(theta / 2, abs=1e-10)
    assert _angle(mid, z1) == pytest.approx(theta / 2, abs=1e-10)
    # the angle grows linearly in s (constant speed along the great circle)
    np.testing.assert_allclose([_angle(z0, p) for p in path], s * theta, atol=1e-9)


def test_slerp_nearly_parallel_is_linear():
    rng = np.random.default_rng(1)
    z0 = rng.standard_normal(N)
    z1 = z0 + 1e-9 * rng.standard_normal(N)
    s = np.linspace(0, 1, 7)
    path = slerp(z0, z1, s)
    assert np.isfinite(path).all()
    np.testing.assert_allclose(path, (1 - s[:, None]) * z0 + s[:, None] * z1, rtol=0, atol=1e-12)


def test_slerp_opposite_latents_stay_on_the_sphere():
    z0 = np.random.default_rng(2).standard_normal(N)
    z1 = -z0
    s = np.linspace(0, 1, 21)
    path = slerp(z0, z1, s)
    assert np.isfinite(path).all()
    np.testing.assert_allclose(path[0], z0, atol=1e-12)
    np.testing.assert_allclose(path[-1], z1, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(path, axis=1), np.linalg.norm(z0), rtol=1e-9)
    # a continuous path: no step longer than a few times the even spacing pi |z| / 20
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() < 2 * math.pi * np.linalg.norm(z0) / 20


def test_slerp_opposite_axis_latents_turn_through_an_orthogonal_direction():
    """Opposite latents along a coordinate axis (the direction chosen to turn through must not be that
    axis): the midpoint is finite, on the sphere and orthogonal to both ends."""
    z0 = np.zeros(N)
    z0[0] = 3.0
    mid = slerp(z0, -z0, 0.5)
    assert np.isfinite(mid).all()
    assert np.linalg.norm(mid) == pytest.approx(3.0) and abs(np.dot(mid, z0)) < 1e-9


def test_slerp_vectorised_equals_scalar():
    rng = np.random.default_rng(3)
    s = np.array([0.0, 0.1, 0.37, 0.5, 0.8, 1.0])
    for z0, z1 in [(rng.standard_normal(N), rng.standard_normal(N)), (np.ones(N), -np.ones(N))]:
        vec = slerp(z0, z1, s)
        assert vec.shape == (len(s), N)
        np.testing.assert_allclose(vec, np.stack([slerp(z0, z1, float(x)) for x in s]), rtol=0, atol=1e-12)
        assert slerp(z0, z1, 0.3).shape == (N,)


# ---- interpolation and transition ---------------------------------------------------------------


def test_interpolate_ends(G):
    z0, z1 = latent(10), latent(11)
    np.testing.assert_allclose(interpolate(G, z0, z1, 0.0), gen(G, z0), atol=1e-6)
    np.testing.assert_allclose(interpolate(G, z0, z1, 1.0), gen(G, z1), atol=1e-6)
    assert not np.allclose(interpolate(G, z0, z1, 0.5), gen(G, z0), atol=1e-3)


def test_transition_frames(G):
    z0, z1 = latent(10), latent(11)
    x = transition(G, z0, z1)
    assert x.shape == (T, G.cfg.pose_dim)
    np.testing.assert_allclose(x[0], gen(G, z0)[0], atol=1e-5)
    np.testing.assert_allclose(x[-1], gen(G, z1)[T - 1], atol=1e-5)
    t = 12  # any frame t is frame t of the clip at s = t / (T - 1)
    np.testing.assert_allclose(x[t], gen(G, slerp(z0, z1, t / (T - 1)))[t], atol=1e-5)


# ---- key-pose search ----------------------------------------------------------------------------


def test_search_beats_random_and_lands_timed_keys(G, spec, clip_true):
    keys = [Key(pose=clip_true[5]), Key(pose=clip_true[20], frame=20), Key(pose=clip_true[10], frame=25)]
    r = search_keys(G, spec, keys, SearchConfig(**FAST))
    start = random_error(G, spec, keys)
    assert r.error < r.history[0] and r.error < 0.5 * start, (r.error, r.history[0], start)
    assert r.key_frames[1:] == [20, 25]  # timed keys land where they were asked to, even frame 25
    assert r.iterations == len(r.history) <= FAST["generations"]
    # the reported error is the objective of the returned latent
    obj = KeyObjective(G, keys, channel_weights(spec, "normalised"), prior=0.0)
    with torch.no_grad():
        assert float(obj(torch.tensor(r.z[None], dtype=torch.float32))[0]) == pytest.approx(r.error, rel=1e-4)
    assert np.linalg.norm(r.z) == pytest.approx(math.sqrt(N))
    np.testing.assert_allclose(r.clip, gen(G, r.z), atol=1e-5)


def test_search_stops_at_the_tolerance(G, spec, clip_true):
    r = search_keys(G, spec, [Key(pose=clip_true[7])], SearchConfig(popsize=8, generations=150, tol=0.1, cma_runs=2))
    assert r.error < 0.1  # a perfect solution exists, and one key in 8 dimensions is easy
    assert r.iterations < 150 and r.evaluations == r.iterations * 8 * 2  # stopped early, at the tolerance
    assert (np.diff(r.history) <= 0).all() and r.history[-1] == pytest.approx(r.error, rel=1e-5)


def test_search_is_reproducible(G, spec, clip_true):
    keys = [Key(pose=clip_true[4]), Key(pose=clip_true[22])]
    a, b = (search_keys(G, spec, keys, SearchConfig(seed=7, **FAST)) for _ in range(2))
    assert np.array_equal(a.z, b.z) and a.error == b.error and a.history == b.history
    c = search_keys(G, spec, keys, SearchConfig(seed=8, **FAST))
    assert not np.array_equal(a.z, c.z)


def test_partial_keys_ignore_masked_out_channels(G, spec, clip_true):
    mask = np.zeros(spec.dim)
    legs = [i for j in ("UpperLeg_L", "LowerLeg_L", "UpperLeg_R") for i in spec.joint_channels(j)]
    mask[legs] = 1.0
    pose = clip_true[12].copy()
    other = pose.copy()
    other[mask == 0] = np.random.default_rng(0).uniform(-1, 1, int((mask == 0).sum()))
    cfg = SearchConfig(seed=1, **FAST)
    a = search_keys(G, spec, [Key(pose=pose, mask=mask)], cfg)
    b = search_keys(G, spec, [Key(pose=other, mask=mask)], cfg)
    assert np.array_equal(a.z, b.z) and a.error == b.error and a.key_errors_deg == b.key_errors_deg
    # ... while a counted channel does change the search
    moved = pose.copy()
    moved[legs[0]] = -pose[legs[0]]
    c = search_keys(G, spec, [Key(pose=moved, mask=mask)], cfg)
    assert not np.array_equal(a.z, c.z)
    # the error only counts the masked channels
    d = np.abs(a.clip[a.key_frames[0]] - pose)
    assert a.error == pytest.approx(np.sqrt((d[legs] ** 2).sum()), rel=1e-4, abs=1e-6)


def test_restarts_evaluate_k_populations_per_iteration(G, spec, clip_true):
    keys = [Key(pose=clip_true[3]), Key(pose=clip_true[17])]
    r = search_keys(G, spec, keys, SearchConfig(popsize=6, generations=15, tol=0.0, cma_runs=3))
    assert r.iterations == 15
    assert r.evaluations == 15 * 6 * 3
    one = search_keys(G, spec, keys, SearchConfig(popsize=6, generations=15, tol=0.0))
    assert one.evaluations == 15 * 6


def test_refinement_never_makes_it_worse(G, spec, clip_true):
    keys = [Key(pose=clip_true[2]), Key(pose=clip_true[14]), Key(pose=clip_true[27])]
    for seed in (0, 1):
        plain = search_keys(G, spec, keys, SearchConfig(popsize=6, generations=10, seed=seed))
        refined = search_keys(G, spec, keys, SearchConfig(popsize=6, generations=10, seed=seed, refine_steps=30))
        assert refined.error <= plain.error + 1e-6
        assert refined.iterations <= plain.iterations + 30
    g = search_keys(G, spec, keys, SearchConfig(gradient_steps=40, gradient_starts=3, seed=0))
    assert np.isfinite(g.error) and g.error < random_error(G, spec, keys)
    assert g.iterations <= 40 and g.evaluations == 3 * g.iterations


def test_degrees_weighting_reports_consistent_errors(G, spec, clip_true):
    keys = [Key(pose=clip_true[6]), Key(pose=clip_true[19], frame=19)]
    r = search_keys(G, spec, keys, SearchConfig(weighting="degrees", **FAST))
    scale = spec.channel_scale()
    angle = np.array([spec.is_angle(n) for n in spec.names])
    assert angle.sum() > 0 and (~angle).sum() > 0
    errs, rms = [], []
    for k, f in zip(keys, r.key_frames):
        d = np.abs(r.clip[f] - k.pose) * scale  # degrees (angles) or raw units
        errs.append(d[angle].mean())
        rms.append(np.sqrt(np.mean(d ** 2)))
    np.testing.assert_allclose(r.key_errors_deg, errs, rtol=1e-5)
    assert r.error == pytest.approx(sum(rms), rel=1e-4)  # "degrees": the objective is an RMS per key
    assert len(r.key_errors_deg) == 2 and r.key_frames[1] == 19


def test_bad_keys_are_rejected(G, spec, clip_true):
    good = clip_true[0]
    with pytest.raises(ValueError, match=f"has {spec.dim - 1} values; the model's poses have {spec.dim}"):
        search_keys(G, spec, [Key(pose=good[:-1], label="short")])
    with pytest.raises(ValueError, match=r"frame 30 is outside the clip \(0\.\.29\)"):
        search_keys(G, spec, [Key(pose=good, frame=T)])
    with pytest.raises(ValueError, match="outside the clip"):
        search_keys(G, spec, [Key(pose=good, frame=-1)])
    with pytest.raises(ValueError, match="at least one key"):
        search_keys(G, spec, [])
    with pytest.raises(ValueError, match="mask has 3 values"):
        search_keys(G, spec, [Key(pose=good, mask=np.ones(3))])
    with pytest.raises(ValueError, match="weighting must be"):
        search_keys(G, spec, [Key(pose=good)], SearchConfig(weighting="cm"))


# ---- compose ------------------------------------------------------------------------------------


def compose_length(n: int, hold: list[bool], overlap: int) -> int:
    """n - 1 transitions plus the held clips, T frames each; every seam shares ``overlap`` frames."""
    parts = n - 1 + sum(hold)
    return parts * T - (parts - 1) * overlap


def test_compose_lengths(G):
    zs = [latent(20 + i) for i in range(4)]
    assert len(compose(G, zs[:3])) == compose_length(3, [False] * 3, 4) == 56
    for hold, overlap in [([True, False, True], 4), ([False, True, False, False], 6), ([False] * 4, 0)]:
        x = compose(G, zs[:len(hold)], hold, overlap=overlap)
        assert x.shape == (compose_length(len(hold), hold, overlap), G.cfg.pose_dim), (hold, overlap)
    np.testing.assert_allclose(compose(G, zs[:1]), gen(G, zs[0]), atol=1e-6)
    np.testing.assert_allclose(compose(G, zs[:1], [True]), gen(G, zs[0]), atol=1e-6)
    with pytest.raises(ValueError, match="at least one segment"):
        compose(G, [])


def test_crossfade_blends_between_the_parts():
    a, b = np.zeros((10, 3)), np.ones((8, 3))
    x = crossfade_concat([a, b], 4)
    assert len(x) == 10 + 8 - 4
    assert (x[:6] == 0).all() and (x[10:] == 1).all()
    seam = x[6:10, 0]
    assert (seam > 0).all() and (seam < 1).all() and (np.diff(seam) > 0).all()  # no overshoot, monotone
    np.testing.assert_array_equal(crossfade_concat([a, b], 0), np.concatenate([a, b]))
    assert len(crossfade_concat([a[:2], b], 4)) == 2 + 8 - 2  # the overlap never exceeds a part


def _root_steps(spec, x: np.ndarray) -> np.ndarray:
    """Frame-to-frame horizontal root displacement of a decoded clip (the tiny skeleton's root has no parent)."""
    _, lpos = decode_normalised(spec, x)
    return np.linalg.norm(np.diff(lpos[:, spec.root][:, [0, 2]], axis=0), axis=1)


def test_compose_root_path_has_no_jump(G, spec):
    zs = [latent(30 + i) for i in range(3)]
    hold = [True, False, True]
    parts = [gen(G, zs[0]), transition(G, zs[0], zs[1]), transition(G, zs[1], zs[2]), gen(G, zs[2])]
    x = compose(G, zs, hold, overlap=4)
    np.testing.assert_allclose(x, crossfade_concat(parts, 4), atol=1e-6)
    # Each part's largest step, counting its last frame's velocity (which a seam also plays).
    inside = max(_root_steps(spec, np.concatenate([p, p[-1:]])).max() for p in parts)
    steps = _root_steps(spec, x)
    assert steps.max() <= inside * (1 + 1e-6) + 1e-9
    # Concatenating the decoded parts (absolute positions, each from the origin) would jump.
    naive = np.concatenate([decode_normalised(spec, p)[1][:, spec.root][:, [0, 2]] for p in parts])
    assert np.linalg.norm(np.diff(naive, axis=0), axis=1).max() > inside


# ---- command line -------------------------------------------------------------------------------


def _cli(*args):
    r = subprocess.run([sys.executable, "-m", "dcmm.cli", *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return r


def _read_bvh(path):
    from dcmm.io.bvh import read_bvh

    return read_bvh(path)


def test_cli_end_to_end(G, spec, clip_true, tmp_path, capsys):
    from dcmm.modelfile import save_model

    model = tmp_path / "m.safetensors"
    save_model(model, "dcmm", G, spec, {"steps": 0})
    clip = tmp_path / "clip.bvh"
    write_motion(clip, spec, clip_true)
    assert _read_bvh(clip).num_frames == T

    out = tmp_path / "key.bvh"
    r = _cli("keypose", "--model", model, "--key", f"{clip}:3", "--key", f"{clip}:9@4", "--json",
             "--max-iter", 30, "--detail-weight", 1, "--out", out)  # a light penalty: this tiny G uses the code
    ordered = json.loads(_cli("keypose", "--model", model, "--key", f"{clip}:20", "--key", f"{clip}:3", "--ordered",
                              "--json", "--max-iter", 10, "--out", tmp_path / "ordered.bvh").stdout)
    assert ordered["key_frames"][0] < ordered["key_frames"][1]
    rep = json.loads(r.stdout)
    assert {"error", "key_frames", "key_errors_deg", "iterations", "seconds", "bvh", "latent"} <= rep.keys()
    assert len(rep["key_frames"]) == len(rep["key_errors_deg"]) == 2 and rep["key_frames"][1] == 4
    assert 1 <= rep["iterations"] <= 2 * 30 and rep["seconds"] > 0 and np.isfinite(rep["error"])  # z, then detail
    latent_a = tmp_path / "key.latent.json"
    assert out.exists() and latent_a.exists() and rep["latent"] == str(latent_a)
    assert _read_bvh(out).num_frames == T
    saved = json.loads(latent_a.read_text())
    assert len(saved["z"]) == N and np.shape(saved["detail"]) == G.detail_shape  # the default method's detail code
    assert rep["detail_rms"] > 0

    latent_b = tmp_path / "b.latent.json"
    save_latent(latent_b, latent(5))
    for cmd, extra in (("interpolate", ["--t", "0.5"]), ("transition", [])):
        dst = tmp_path / f"{cmd}.bvh"
        _cli(cmd, latent_a, latent_b, *extra, "--model", model, "--fps", 30, "--out", dst)
        m = _read_bvh(dst)
        assert m.frame_time == pytest.approx(1 / 30, rel=1e-4)
        assert 3 * (T - 1) <= m.num_frames <= 3 * T  # 3 s resampled from 10 to 30 fps
    assert (tmp_path / "interpolate.latent.json").exists()

    timeline = tmp_path / "timeline.json"
    segments = [{"latent": latent_a.name}, {"keys": [f"{clip.name}:12"], "hold": True}, {"latent": latent_b.name}]
    timeline.write_text(json.dumps({"mode": "transitions", "via": "paper", "overlap": 4, "segments": segments}))
    dst = tmp_path / "long.bvh"
    r = _cli("compose", timeline, "--model", model, "--max-iter", 20, "--out", dst)
    frames = compose_length(3, [False, True, False], 4)
    assert f"{frames} frames" in r.stdout and "(transitions)" in r.stdout
    assert _read_bvh(dst).num_frames == frames
    segments[1].pop("hold")
    timeline.write_text(json.dumps({"overlap": 4, "segments": segments}))  # default mode: continuous
    r = _cli("compose", timeline, "--model", model, "--max-iter", 20, "--out", dst)
    assert f"{T + 2 * (T - 4)} frames" in r.stdout and "(continuous)" in r.stdout
    met = re.search(r"keys of the key segments met within ([0-9.]+) deg \(before the warp up to ([0-9.]+) deg", r.stdout)
    assert met and float(met[1]) < 0.01 < float(met[2])  # the key segment's key holds in the file, as in keypose
    r = _cli("compose", timeline, "--model", model, "--max-iter", 20, "--no-exact", "--out", dst)
    assert "met within" not in r.stdout

    from dcmm.cli import main  # the error path, in-process (a subprocess costs seconds of imports)

    assert main(["keypose", "--model", str(model), "--key", f"{clip}:3@30", "--out", str(tmp_path / "bad.bvh")]) == 2
    assert "frame 30 is outside the clip" in capsys.readouterr().err
    assert not (tmp_path / "bad.bvh").exists()


def test_position_decoder_matches_numpy_fk(tmp_path):
    from dcmm.positions import clip_positions
    from dcmm.features_torch import PositionDecoder
    from tests.tinydata import tiny_dataset
    ds = tiny_dataset(tmp_path)
    x = ds.windows(ds.window_indices("train")[:3])
    pos = PositionDecoder(ds.spec)(torch.tensor(x)).numpy()
    for i in range(3):
        assert np.abs(pos[i] - clip_positions(ds.spec, x[i])).max() < 1e-3
    names = ds.spec.skeleton.names
    joints = [names.index(j) for j in ("Foot_R", "Head", "Foot_R")]  # any order, repeats allowed
    part = PositionDecoder(ds.spec)(torch.tensor(x), frames=[3, 17, 29], joints=joints).numpy()
    np.testing.assert_allclose(part, pos[:, [3, 17, 29]][:, :, joints], atol=1e-5)  # the same positions


def test_timed_position_keys_score_as_on_the_whole_clip(tmp_path):
    """Timed joint-position keys decode only their frames and chains; the objective is unchanged."""
    from dcmm.features_torch import PositionDecoder
    from tests.tinydata import tiny_dataset

    ds = tiny_dataset(tmp_path)
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=8, pose_dim=ds.spec.dim, widths=(16, 16, 8, 8, 8))).eval()
    x = ds.windows(ds.window_indices("train")[:1])
    target = PositionDecoder(ds.spec)(torch.tensor(x))[0].numpy()  # (T, J, 3)
    names = ds.spec.skeleton.names
    keys = [Key(pose=None, joint=j, frame=f, position=target[f, names.index(j)] + 3.0)
            for j, f in (("Foot_R", 4), ("Head", 20), ("Foot_L", 4))] + [Key(pose=x[0, 9])]
    w = channel_weights(ds.spec, "normalised")
    timed = KeyObjective(G, keys, w, 0.0, ds.spec)
    assert timed.pos_frames == [4, 20]
    whole = KeyObjective(G, keys, w, 0.0, ds.spec)
    whole.pos_frames = whole.pos_slot = None  # the same keys scored through the whole clip's positions
    z = torch.randn(5, 8)
    with torch.no_grad():
        np.testing.assert_allclose(timed(z)[0].numpy(), whole(z)[0].numpy(), rtol=1e-5)
        np.testing.assert_allclose(timed(z)[3].numpy(), whole(z)[3].numpy(), rtol=1e-5)


def test_position_key_distance_is_the_weighted_euclidean_distance(tmp_path):
    """A joint-position key scores position_weight (default 0.05 per cm) times the distance in cm at
    every frame (free key) or at its frame (timed key), computed from the clip's own positions."""
    from dcmm.positions import clip_positions
    from tests.tinydata import tiny_dataset

    ds = tiny_dataset(tmp_path)
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=8, pose_dim=ds.spec.dim, widths=(16, 16, 8, 8, 8))).eval()
    clips = torch.tensor(ds.windows(ds.window_indices("train")[:2]))  # (2, T, D)
    head = ds.spec.skeleton.index("Head")
    target = np.array([3.0, 150.0, -7.0])
    want = 0.05 * np.stack([np.linalg.norm(clip_positions(ds.spec, c.numpy())[:, head] - target, axis=-1)
                            for c in clips])  # (2, T)
    w = channel_weights(ds.spec, "normalised")
    free = KeyObjective(G, [Key(pose=None, joint="Head", position=target)], w, 0.0, ds.spec)
    with torch.no_grad():
        np.testing.assert_allclose(free.distances(clips)[:, 0].numpy(), want, rtol=1e-4)
        timed = KeyObjective(G, [Key(pose=None, joint="Head", position=target, frame=7)], w, 0.0, ds.spec)
        d = timed.distances(clips)[:, 0].numpy()
    np.testing.assert_allclose(d[:, 7], want[:, 7], rtol=1e-4)
    assert np.isinf(np.delete(d, 7, axis=1)).all()  # any other frame is not allowed
    at = clip_positions(ds.spec, clips[0].numpy())[7, head]  # a key met exactly scores (nearly) zero
    with torch.no_grad():
        hit = KeyObjective(G, [Key(pose=None, joint="Head", position=at, frame=7)], w, 0.0, ds.spec)
        assert float(hit.distances(clips)[0, 0, 7]) < 1e-3


def test_an_infeasible_latent_does_not_make_the_others_infeasible():
    """Ordered landing per latent of a batch: a latent whose keys cannot land in order scores +inf,
    the others keep their finite distances."""
    class Tiny:
        frames, latent_dim, spherical = 6, 4, True

    keys = [Key(pose=np.zeros(2)), Key(pose=np.zeros(2))]
    obj = KeyObjective(Tiny(), keys, np.ones(2), 0.0, ordered=True)
    d = torch.rand(2, 2, 6)
    d[0, 1] = float("inf")  # latent 0: the second key lands nowhere
    per_key, frames = obj.landing(d)
    assert torch.isinf(per_key[0]).all() and torch.isfinite(per_key[1]).all()
    assert frames[1, 0] < frames[1, 1]


def test_joint_position_key_search(tmp_path):
    from dcmm.features_torch import PositionDecoder
    from dcmm.models import Generator, GeneratorConfig
    from tests.tinydata import tiny_dataset
    ds = tiny_dataset(tmp_path)
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=8, pose_dim=ds.spec.dim, widths=(16, 16, 8, 8, 8))).eval()
    z_true = torch.randn(1, 8)
    with torch.no_grad():
        target = PositionDecoder(ds.spec)(G(z_true))[0, 12, ds.spec.skeleton.index("Head")].numpy()
    key = Key(pose=None, frame=12, joint="Head", position=target, label="head")
    r = search_keys(G, ds.spec, [key], SearchConfig(generations=150, tol=0.05, seed=1))
    assert r.key_frames == [12]
    assert r.key_errors_cm[0] < 5.0 and np.isnan(r.key_errors_deg[0])
    with pytest.raises(ValueError, match="no joint"):
        search_keys(G, ds.spec, [Key(pose=None, joint="Tail", position=target)], SearchConfig(generations=2))


def test_compose_continuous_length_and_start(tmp_path):
    from dcmm.search import Segment
    from dcmm.timeline import compose_continuous
    from dcmm.models import Generator, GeneratorConfig
    from tests.tinydata import tiny_dataset
    ds = tiny_dataset(tmp_path)
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=8, pose_dim=ds.spec.dim, widths=(16, 16, 8, 8, 8))).eval()
    zs = [np.random.default_rng(i).standard_normal(8) for i in range(3)]
    with torch.no_grad():
        clip0 = G(torch.tensor(zs[0][None], dtype=torch.float32))[0].numpy()
    key = Key(pose=clip0[5], label="k")
    segs = [Segment(z=zs[0]), Segment(keys=[key]), Segment(z=zs[2])]
    comp = compose_continuous(G, ds.spec, segs, overlap=4, cfg=SearchConfig(generations=15, seed=0))
    x, seams = comp.clip, comp.seam_errors
    assert x.shape == (30 + 2 * (30 - 4), ds.spec.dim)
    assert np.allclose(x[:26], clip0[:26])  # the first segment plays untouched up to the first overlap
    assert len(seams) == 2 and all(np.isfinite(seams))
    # the key segment's key, at its frame of the long clip (segment 1 starts at 26), is what the warp pins
    assert comp.keys == [key] and 26 <= comp.key_frames[0] < 56
    from dcmm.search.warp import exact_motion
    _, warp = exact_motion(ds.spec, x, comp.keys, comp.key_frames, fps=30.0)
    assert warp.keys[0].error_before_deg > 0.01 > warp.keys[0].max_error_after_deg
    with pytest.raises(ValueError, match="at least one segment"):
        compose_continuous(G, ds.spec, [])


def test_partial_key_masks_name_the_root_and_refuse_empty(tmp_path):
    from tests.tinydata import tiny_dataset
    ds = tiny_dataset(tmp_path)
    root_name = ds.spec.skeleton.names[ds.spec.root]
    assert np.array_equal(ds.spec.joint_mask([root_name]), ds.spec.joint_mask(["root"]))
    assert ds.spec.joint_mask([root_name]).sum() == 6
    with pytest.raises(ValueError, match="no joint"):
        ds.spec.joint_mask(["Tail"])


def test_compose_continuous_rejects_bad_overlap(tmp_path):
    from dcmm.search import Segment
    from dcmm.timeline import compose_continuous
    from dcmm.models import Generator, GeneratorConfig
    from tests.tinydata import tiny_dataset
    ds = tiny_dataset(tmp_path)
    G = Generator(GeneratorConfig(latent_dim=8, pose_dim=ds.spec.dim, widths=(16, 16, 8, 8, 8))).eval()
    segs = [Segment(z=np.ones(8)), Segment(z=-np.ones(8))]
    for bad in (0, 30):
        with pytest.raises(ValueError, match="overlap"):
            compose_continuous(G, ds.spec, segs, overlap=bad)


def test_screening_starts_from_the_best_random_latent(G, spec, clip_true):
    """With one Adam step the result is the best of the screened latents, computed here by hand."""
    from dcmm.models import project_latent

    keys = [Key(pose=clip_true[4]), Key(pose=clip_true[21])]
    cfg = SearchConfig(screen=64, gradient_starts=1, gradient_steps=1, seed=5, prior=0.0)
    r = search_keys(G, spec, keys, cfg)
    obj = KeyObjective(G, keys, channel_weights(spec, "normalised"), prior=0.0)
    z = project_latent(torch.tensor(np.random.default_rng(5).standard_normal((64, N)), dtype=torch.float32))
    with torch.no_grad():
        err = obj(z)[0].numpy()
    assert r.error == pytest.approx(float(err.min()), rel=1e-5)
    assert r.evaluations == 64 + 1
    unscreened = search_keys(G, spec, keys, SearchConfig(gradient_starts=1, gradient_steps=1, seed=5, prior=0.0))
    assert unscreened.error >= r.error  # its single start is the first of the same 64 draws


def test_named_methods_and_the_precise_default(G, spec, clip_true):
    from dcmm.search import DEFAULT_METHOD, METHODS

    assert DEFAULT_METHOD == "precise"
    assert set(METHODS) >= {"precise", "fast", "paper", "restarts", "refine", "gradient"}
    paper = method_config("paper")
    assert (paper.popsize, paper.sigma, paper.generations, paper.tol) == (10, 1.0, 1000, 0.01)  # the paper's settings
    assert paper == SearchConfig()  # the config's defaults are the paper's method
    assert method_config("paper", max_iter=7).generations == 7
    with pytest.raises(ValueError, match="unknown search method"):
        method_config("nope")
    keys = [Key(pose=clip_true[3]), Key(pose=clip_true[15]), Key(pose=clip_true[26])]
    a, b = (search_keys(G, spec, keys, method_config(seed=2)) for _ in range(2))
    assert np.array_equal(a.z, b.z) and a.error == b.error  # same seed, same result
    assert a.error < 0.5 * random_error(G, spec, keys)
    assert a.iterations <= METHODS["precise"]["gradient_steps"] + METHODS["precise"]["detail_steps"]
    capped = search_keys(G, spec, keys, method_config("fast", seed=2, max_iter=5))
    assert capped.iterations <= 5  # max_iter caps Adam steps too
    capped = search_keys(G, spec, keys, method_config(seed=2, max_iter=5))
    assert capped.iterations <= 10  # ... and the detail steps
    assert all(p.requires_grad for p in G.parameters())  # refinement gives the weights back as they were


class Codes(torch.nn.Module):
    """A decoder whose codes have no sphere and no detail code (like the Motion Manifold's)."""

    spherical = False
    detail_shape = None

    def __init__(self, G):
        super().__init__()
        self.G, self.latent_dim, self.frames = G, G.latent_dim, G.frames

    def forward(self, z):
        return self.G(z)


def test_prior_only_applies_on_the_latent_sphere(G, spec, clip_true):
    keys = [Key(pose=clip_true[3])]
    w = channel_weights(spec, "normalised")
    assert KeyObjective(Codes(G), keys, w, prior=5.0).prior == 0.0
    assert KeyObjective(G, keys, w, prior=5.0).prior == 5.0


# ---- detail refinement --------------------------------------------------------------------------


def test_zero_detail_code_is_the_plain_generator(G):
    z = torch.tensor(np.stack([latent(1), latent(2)]), dtype=torch.float32)
    C, L = G.detail_shape
    assert (C, L) == (G.cfg.widths[3], T)  # the stage-4 feature map
    with torch.no_grad():
        np.testing.assert_allclose(G(z, detail=torch.zeros(2, C, L)).numpy(), G(z).numpy(), atol=1e-6)
        moved = G(z, detail=torch.full((C, L), 0.5)).numpy()  # one code broadcast over the batch
        assert not np.allclose(moved, G(z).numpy(), atol=1e-3)


def test_detail_refinement_meets_keys_closer_and_its_clip_is_reproducible(G, spec):
    from dcmm.paths import decode_latents

    other = gen(G, latent(21))  # keys from another latent's clip and timed elsewhere: no z meets them exactly
    keys = [Key(pose=other[3], frame=20), Key(pose=other[25], frame=6)]
    base = dict(screen=64, gradient_steps=30, gradient_starts=2, refine_lr=0.05, seed=4, prior=0.0)
    plain = search_keys(G, spec, keys, SearchConfig(**base))
    fine = search_keys(G, spec, keys, SearchConfig(**base, detail_steps=40))
    assert plain.detail is None and fine.detail.shape == G.detail_shape
    np.testing.assert_array_equal(fine.z, plain.z)  # the detail code refines the same latent
    assert fine.error < 0.9 * plain.error
    assert fine.iterations == plain.iterations + 40 == SearchConfig(**base, detail_steps=40).budget
    assert SearchConfig(generations=50, refine_steps=7, detail_steps=60).budget == 50 + 7 + 60
    assert method_config("paper", max_iter=50, refine_steps=7, detail_steps=60).budget == 50 + 7 + 50  # a cap
    np.testing.assert_allclose(decode_latents(G, fine.z, fine.detail[None])[0], fine.clip, atol=1e-5)
    tight = search_keys(G, spec, keys, SearchConfig(**base, detail_steps=40, detail_weight=1e5))
    rms = lambda d: float(np.sqrt(np.mean(d ** 2)))  # noqa: E731
    tight_rms = 0.0 if tight.detail is None else rms(tight.detail)  # None: the best code was zero
    assert tight_rms < 0.5 * rms(fine.detail)  # the penalty keeps the code small
    assert fine.error <= tight.error
    assert fine.to_json()["detail_rms"] == pytest.approx(rms(fine.detail))


def test_detail_refinement_needs_a_detail_code(G, spec, clip_true):
    with pytest.raises(ValueError, match="detail"):
        search_keys(Codes(G), spec, [Key(pose=clip_true[3])], SearchConfig(gradient_steps=2, detail_steps=2))


def test_edits_carry_detail_codes(G):
    from dcmm.paths import decode_latents, lerp_details

    z0, z1 = latent(10), latent(11)
    d0 = np.random.default_rng(0).normal(0.0, 0.3, G.detail_shape)
    end0 = decode_latents(G, z0, d0[None])[0]
    np.testing.assert_allclose(interpolate(G, z0, z1, 0.0, d0, None), end0, atol=1e-6)
    np.testing.assert_allclose(interpolate(G, z0, z1, 1.0, d0, None), gen(G, z1), atol=1e-6)
    x = transition(G, z0, z1, d0, None)
    np.testing.assert_allclose(x[0], end0[0], atol=1e-5)  # starts like G(z0, d0) ...
    np.testing.assert_allclose(x[-1], gen(G, z1)[T - 1], atol=1e-5)  # ... and ends like G(z1)
    np.testing.assert_allclose(lerp_details(G, d0, None, 0.25), 0.75 * d0)
    assert lerp_details(G, None, None, 0.5) is None
    assert lerp_details(G, d0, d0, np.linspace(0, 1, 5)).shape == (5, *G.detail_shape)
    long = compose(G, [z0, z1], [True, False], overlap=4, details=[d0, None])
    np.testing.assert_allclose(long[:T - 4], end0[:T - 4], atol=1e-5)  # the held first segment is G(z0, d0)


def test_latent_files_keep_the_detail_code(G, tmp_path):
    from dcmm.generate import load_code, load_latent

    d = np.random.default_rng(1).normal(0.0, 0.3, G.detail_shape)
    path = tmp_path / "a.latent.json"
    save_latent(path, latent(1), d, error=0.5)
    z, back = load_code(path, N, G.detail_shape)
    np.testing.assert_allclose(z, latent(1))
    np.testing.assert_allclose(back, d, atol=1e-6)
    np.testing.assert_allclose(load_latent(path, N), latent(1))
    with pytest.raises(ValueError, match="detail code has shape"):
        load_code(path, N, (3, 4))
    save_latent(path, latent(1))
    assert load_code(path, N, G.detail_shape)[1] is None


# ---- ordered keys -------------------------------------------------------------------------------


def test_ordered_landing_is_the_best_increasing_assignment():
    import itertools

    from dcmm.search import ordered_landing

    rng = np.random.default_rng(0)
    for trial in range(20):
        K, T = int(rng.integers(1, 4)), int(rng.integers(3, 7))
        d = rng.random((2, K, T))
        d[d > 0.85] = np.inf  # frames where a key may not land
        per_key, frames = ordered_landing(torch.tensor(d))
        for b in range(2):
            totals = {fs: sum(d[b, k, f] for k, f in enumerate(fs)) for fs in itertools.combinations(range(T), K)}
            best = min(totals.values())
            got = float(per_key[b].sum())
            if np.isinf(best):
                assert np.isinf(got)
                continue
            assert got == pytest.approx(best)
            fs = frames[b].tolist()
            assert fs == sorted(set(fs)) and sum(d[b, k, f] for k, f in enumerate(fs)) == pytest.approx(best)


def test_ordered_search_keeps_the_keys_order(G, spec, clip_true):
    keys = [Key(pose=clip_true[f]) for f in (25, 5, 15)]  # the clip holds them in another order
    base = dict(screen=64, gradient_steps=40, gradient_starts=2, refine_lr=0.05, seed=3, prior=0.0)
    ordered = search_keys(G, spec, keys, SearchConfig(**base, ordered=True))
    f = ordered.key_frames
    assert f[0] < f[1] < f[2]
    w = channel_weights(spec, "normalised")
    z = project_latent(torch.tensor(np.random.default_rng(1).standard_normal((16, N)), dtype=torch.float32))
    with torch.no_grad():
        err = KeyObjective(G, keys, w, 0.0, ordered=True)(torch.tensor(ordered.z[None], dtype=torch.float32))[0]
        free, strict = KeyObjective(G, keys, w, 0.0)(z)[0], KeyObjective(G, keys, w, 0.0, ordered=True)(z)[0]
    assert float(err[0]) == pytest.approx(ordered.error, rel=1e-5)  # the reported error is the ordered one
    assert torch.all(free <= strict + 1e-6) and torch.any(free < strict - 1e-3)  # a constraint: never lower
    timed = search_keys(G, spec, [Key(pose=clip_true[3], frame=20), Key(pose=clip_true[9], frame=10)],
                        SearchConfig(ordered=True, generations=2))  # timed keys are exempt from the order
    assert timed.key_frames == [20, 10]
    with pytest.raises(ValueError, match="cannot appear in the order given"):  # more keys than frames
        KeyObjective(G, [Key(pose=clip_true[0])] * (T + 1), channel_weights(spec, "normalised"), 0.0, ordered=True)


def test_check_key_order_counts_the_frames_free_keys_need():
    """Free keys need one frame each, keys of one group (one source frame) share one, timed keys
    none: the check a server runs before it queues an ordered search."""
    from dcmm.search import check_key_order
    from dcmm.errors import InputError

    p = np.zeros(3)
    check_key_order([Key(pose=p)] * 4, 4)
    check_key_order([Key(pose=p)], 1)
    with pytest.raises(InputError, match=r"ordered keys need 5 increasing frames of 0\.\.3"):
        check_key_order([Key(pose=p)] * 5, 4)
    check_key_order([Key(pose=p, group="a.bvh:7")] * 5, 4)
    check_key_order([Key(pose=p)] * 4 + [Key(pose=p, frame=0)] * 3, 4)
    with pytest.raises(InputError):
        check_key_order([Key(pose=p, group="a")] * 2 + [Key(pose=p, group="b")] * 2 + [Key(pose=p)], 2)


def test_ordered_landing_lets_keys_of_one_source_frame_share_it():
    import itertools

    from dcmm.search import ordered_landing

    rng = np.random.default_rng(1)
    for trial in range(20):
        K, T = int(rng.integers(2, 5)), int(rng.integers(2, 6))
        tie = [False] + [bool(b) for b in rng.integers(0, 2, K - 1)]
        d = torch.tensor(rng.random((1, K, T)))
        per_key, frames = ordered_landing(d, tie)

        def allowed(fs):
            return all(fs[k] > fs[k - 1] or (tie[k] and fs[k] == fs[k - 1]) for k in range(1, K))

        totals = [sum(float(d[0, k, f]) for k, f in enumerate(fs))
                  for fs in itertools.product(range(T), repeat=K) if allowed(fs)]
        if not totals:
            assert torch.isinf(per_key).all()
            continue
        assert allowed(frames[0].tolist()) and float(per_key.sum()) == pytest.approx(min(totals))
    # Two keys of one source frame on a clip of one frame: feasible only as a tie.
    d = torch.zeros(1, 2, 1)
    assert torch.isinf(ordered_landing(d)[0]).all() and ordered_landing(d, [False, True])[1].tolist() == [[0, 0]]


def test_keys_of_one_group_may_land_together(G, spec, clip_true):
    w = channel_weights(spec, "normalised")
    same = [Key(pose=clip_true[7], group="a.bvh:7"), Key(pose=clip_true[7], group="a.bvh:7")]
    other = [Key(pose=clip_true[7]), Key(pose=clip_true[7])]
    z = torch.tensor(np.stack([latent(3), latent(4)]), dtype=torch.float32)
    with torch.no_grad():
        _, _, _, d = KeyObjective(G, same, w, 0.0, ordered=True)(z)
        f_same = KeyObjective(G, same, w, 0.0, ordered=True).landing(d)[1]
        f_other = KeyObjective(G, other, w, 0.0, ordered=True).landing(d)[1]
    assert torch.all(f_same[:, 0] == f_same[:, 1])  # one pose twice: the best frame for both
    assert torch.all(f_other[:, 1] > f_other[:, 0])  # without a shared source frame: strictly later


def test_slerp_follows_the_great_circle_at_any_angle():
    """Small (0.5 rad) and wide (2.5 rad) angles: constant norm and angle s * theta, no special branch."""
    rng = np.random.default_rng(4)
    z0 = rng.standard_normal(N)
    u = rng.standard_normal(N)
    u -= np.dot(u, z0) / np.dot(z0, z0) * z0
    u *= np.linalg.norm(z0) / np.linalg.norm(u)
    s = np.linspace(0, 1, 9)
    for theta in (0.5, 2.5):
        z1 = math.cos(theta) * z0 + math.sin(theta) * u
        path = slerp(z0, z1, s)
        np.testing.assert_allclose(np.linalg.norm(path, axis=1), np.linalg.norm(z0), rtol=1e-12)
        np.testing.assert_allclose([_angle(z0, p) for p in path], s * theta, atol=1e-9)


def test_slerp_opposite_latents_move_at_constant_speed():
    z0 = np.random.default_rng(5).standard_normal(N)
    s = np.linspace(0, 1, 9)
    path = slerp(z0, -z0, s)
    np.testing.assert_allclose([_angle(z0, p) for p in path], s * math.pi, atol=1e-9)


def test_slerp_survives_rounding_past_plus_minus_one():
    """Parallel or opposite latents of different norms can give cos(theta) just outside [-1, 1]."""
    found = {1: False, -1: False}
    for seed in range(200):
        z0 = np.random.default_rng(seed).standard_normal(N)
        for sign in (1, -1):
            z1 = sign * 3.0 * z0
            cos = np.dot(z0, z1) / (np.linalg.norm(z0) * np.linalg.norm(z1))
            if abs(cos) > 1.0:
                found[sign] = True
                path = slerp(z0, z1, np.linspace(0, 1, 5))
                assert np.isfinite(path).all()
                np.testing.assert_allclose(path[-1], z1, atol=1e-9)
    assert all(found.values()), "no seed rounds past +-1; pick other latents"


def test_interpolation_and_transition_reach_the_second_detail_code(G):
    from dcmm.paths import decode_latents
    z0, z1 = latent(10), latent(11)
    rng = np.random.default_rng(2)
    d0, d1 = rng.normal(0.0, 0.3, G.detail_shape), rng.normal(0.0, 0.3, G.detail_shape)
    end1 = decode_latents(G, z1, d1[None])[0]
    np.testing.assert_allclose(interpolate(G, z0, z1, 1.0, d0, d1), end1, atol=1e-6)
    np.testing.assert_allclose(transition(G, z0, z1, d0, d1)[-1], end1[T - 1], atol=1e-5)
    np.testing.assert_allclose(transition(G, z0, z1, None, d1)[-1], end1[T - 1], atol=1e-5)


def test_objective_adds_exactly_the_sphere_prior(G, spec, clip_true):
    """full = error + prior * (|z| - sqrt(N))^2, per latent, for latents on and off the sphere."""
    keys = [Key(pose=clip_true[5]), Key(pose=clip_true[20], frame=20)]
    obj = KeyObjective(G, keys, channel_weights(spec, "normalised"), prior=0.7)
    z = sample_latents(4, N, seed=3) * torch.tensor([[1.0], [0.5], [1.5], [2.0]])
    with torch.no_grad():
        err, full, clips, d = obj(z)
    want = 0.7 * (z.norm(dim=-1) - math.sqrt(N)) ** 2
    torch.testing.assert_close(full - err, want, rtol=1e-5, atol=1e-6)
    assert (full - err)[0] < 1e-4 and (full - err)[3] > 1.0
    torch.testing.assert_close(err, obj.landing(d)[0].sum(-1))


def test_objective_calls_a_decoder_without_detail_codes_plainly(G, spec, clip_true):
    """Decoders that take no ``detail`` argument (e.g. other baselines) are called as G(z)."""
    class Plain(torch.nn.Module):
        latent_dim, frames, spherical, detail_shape = G.latent_dim, G.frames, True, None

        def forward(self, z):
            return G(z)
    keys = [Key(pose=clip_true[5])]
    w = channel_weights(spec, "normalised")
    z = sample_latents(2, N, seed=4)
    with torch.no_grad():
        torch.testing.assert_close(KeyObjective(Plain(), keys, w, 0.0)(z)[0], KeyObjective(G, keys, w, 0.0)(z)[0])


def test_joint_position_keys_need_a_joint_and_three_numbers(G, spec, clip_true):
    w = channel_weights(spec, "normalised")
    for bad in (Key(pose=None, joint="J1", position=np.zeros(2)), Key(pose=None, joint=None, position=np.zeros(3))):
        with pytest.raises(ValueError, match="a joint-position key needs a joint and an"):
            KeyObjective(G, [bad], w, 0.0, spec)
