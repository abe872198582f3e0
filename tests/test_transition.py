"""Transitions (dcmm.transition): inertialization, the searched transition, latent paths, compose,
seam figures and the CLI flags, on the tiny random generator of tests/test_edit.py."""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from dcmm.paths import transition as paper_transition
from dcmm.generate import save_latent
from dcmm.kinematics import forward_kinematics
from dcmm.seams import frame_changes, seam_changes
from dcmm.transition import (Transition, TransitionConfig, compose, finish, first_frame, foot_skate, inertialize,
                             low_pass, make_transition, pin_feet, quintic_offset, refine_feet, repair_edges, resolve,
                             search_transition, transition_keys)
from tests.test_edit import G, N, T, latent, spec  # noqa: F401  (the tiny seeded generator and its fixtures)

FAST = TransitionConfig(method="fast")


def gen(G, z) -> np.ndarray:
    with torch.no_grad():
        return G(torch.tensor(z[None], dtype=torch.float32))[0].numpy().astype(np.float64)


# ---- inertialization ----------------------------------------------------------------------------


def test_quintic_offset_boundary_conditions():
    x0, v0, t1 = np.array([1.0, -2.0, 0.5]), np.array([-0.1, 0.3, 0.0]), 6.0
    t = np.linspace(0.0, 8.0, 801)
    x = quintic_offset(x0, v0, t1, t)
    np.testing.assert_allclose(x[0], x0)
    np.testing.assert_allclose(np.diff(x[:2], axis=0)[0] / 0.01, v0, atol=1e-2)  # x'(0) = v0
    assert np.all(x[t >= t1] == 0.0)
    near = np.searchsorted(t, t1) - 1  # x, x' and x'' reach zero at t1: no step where it stops
    assert np.abs(x[near]).max() < 1e-6
    # a velocity heading away from zero is dropped; zero offset and velocity give zero everywhere
    away = quintic_offset(np.array([1.0]), np.array([0.5]), t1, t)
    np.testing.assert_allclose(away, quintic_offset(np.array([1.0]), np.array([0.0]), t1, t))
    assert not quintic_offset(np.zeros(2), np.zeros(2), t1, t).any()


def test_inertialize_meets_both_clips(G):
    a, b, x = gen(G, latent(1)), gen(G, latent(2)), gen(G, latent(3))
    leave, enter, blend = 20, 4, 6.0
    y = inertialize(x, a, leave, b, enter, blend)
    np.testing.assert_allclose(y[0], a[leave], atol=1e-9)
    np.testing.assert_allclose(y[-1], b[enter], atol=1e-9)
    np.testing.assert_allclose(y[7:T - 7], x[7:T - 7])  # frames further than blend from both seams are X's
    np.testing.assert_allclose(inertialize(x, a, leave, b, enter, 0.0), x)
    for longer in (T - 1.0, 1000.0):  # a decay as long as X or longer still meets both seams
        y = inertialize(x, a, leave, b, enter, longer)
        np.testing.assert_allclose(y[0], a[leave], atol=1e-9)
        np.testing.assert_allclose(y[-1], b[enter], atol=1e-9)
    # the first step into the transition is near A's own step (offset velocity matched), unlike X's
    step_a = a[leave] - a[leave - 1]
    assert np.linalg.norm((y[1] - y[0]) - step_a) < np.linalg.norm((x[1] - x[0]) - step_a)


# ---- configuration ------------------------------------------------------------------------------


def test_resolve_defaults_and_errors():
    assert resolve(TransitionConfig(), T) == (T, T - 5, 4)  # match 2 + edge 3 from A's end and B's start
    assert resolve(TransitionConfig(edge=0), T) == (T, T - 2, 1)
    assert resolve(TransitionConfig(via="paper"), T) == (T, 0, T - 1)
    assert resolve(TransitionConfig(frames=12, leave=5, enter=20, match=3), T) == (12, 5, 20)
    for bad, word in ((TransitionConfig(via="paper", leave=3), "--via search"), (TransitionConfig(via="nope"), "via"),
                      (TransitionConfig(match=0), "match"), (TransitionConfig(frames=T + 1), "length"),
                      (TransitionConfig(frames=3), "length"), (TransitionConfig(leave=T - 1), "leave"),
                      (TransitionConfig(enter=0), "enter"), (TransitionConfig(blend=-1), "blend"),
                      (TransitionConfig(edge=-1), "edge"), (TransitionConfig(smooth=-0.5), "smooth"),
                      (TransitionConfig(edge=T - 1), "match \\+ edge")):
        with pytest.raises(ValueError, match=word):
            resolve(bad, T)


# ---- transitions --------------------------------------------------------------------------------


def test_search_transition_joins_the_clips(G, spec):
    a, b = gen(G, latent(4)), gen(G, latent(5))
    tr = search_transition(G, spec, a, b, FAST)
    assert tr.clip.shape == (T, spec.dim) and (tr.leave, tr.enter, tr.first) == (T - 5, 4, 0)
    np.testing.assert_allclose(tr.clip[0], a[tr.leave], atol=1e-9)
    np.testing.assert_allclose(tr.clip[-1], b[tr.enter], atol=1e-9)
    assert np.isfinite(tr.key_error_deg) and tr.z.shape == (N,)
    np.testing.assert_allclose(tr.raw, gen(G, tr.z), atol=1e-5)  # the searched clip is one latent's clip
    np.testing.assert_allclose(finish(spec, tr.raw, 0, T, a, tr.leave, b, tr.enter, FAST), tr.clip)
    whole = tr.motion(a, b)
    assert len(whole) == tr.leave + T + (T - tr.enter - 1)
    np.testing.assert_allclose(whole[:tr.leave], a[:tr.leave])
    np.testing.assert_allclose(whole[-(T - tr.enter - 1):], b[tr.enter + 1:])
    short = search_transition(G, spec, a, b, TransitionConfig(method="fast", frames=12, leave=5, enter=20))
    assert short.clip.shape == (12, spec.dim) and short.first == 3  # the generated clip's middle, 3 frames in
    np.testing.assert_allclose(short.raw, gen(G, short.z)[3:15], atol=1e-5)
    np.testing.assert_allclose(short.clip[0], a[5], atol=1e-9)
    np.testing.assert_allclose(short.clip[-1], b[20], atol=1e-9)
    same = search_transition(G, spec, a, b, FAST)
    np.testing.assert_allclose(same.clip, tr.clip)  # seeded: same settings, same transition
    with pytest.raises(ValueError, match="frames"):
        search_transition(G, spec, a[:10], b, FAST)


def test_search_transition_is_smoother_than_the_paper(G, spec):
    """The searched clip is one latent's clip; the paper's takes each frame from a different clip."""
    accel = {"search": [], "paper": []}
    for i in range(4):
        z0, z1 = latent(20 + i), latent(40 + i)
        for via in accel:
            x = make_transition(G, spec, z0, z1, cfg=TransitionConfig(via=via, method="fast", seed=i)).clip
            accel[via].append(np.abs(np.diff(x, n=2, axis=0)).mean())
    assert np.mean(accel["search"]) < np.mean(accel["paper"])


def test_latent_paths_keep_the_paper_ends(G, spec):
    z0, z1 = latent(6), latent(7)
    paper = make_transition(G, spec, z0, z1, cfg=TransitionConfig(via="paper"))
    np.testing.assert_allclose(paper.clip, paper_transition(G, z0, z1))
    assert (paper.leave, paper.enter, paper.z) == (0, T - 1, None)
    for via in ("eased", "path"):
        x = make_transition(G, spec, z0, z1, cfg=TransitionConfig(via=via, path_steps=5)).clip
        assert x.shape == (T, spec.dim)
        np.testing.assert_allclose(x[0], gen(G, z0)[0], atol=1e-5)
        np.testing.assert_allclose(x[-1], gen(G, z1)[T - 1], atol=1e-5)
        assert not np.allclose(x, paper.clip, atol=1e-4)


def test_refine_feet_reduces_foot_skating(G, spec):
    from dcmm.features_torch import PositionDecoder

    a, b = gen(G, latent(15)), gen(G, latent(16))
    keys = transition_keys(a, T - 2, b, 1, T, 2)
    z0 = latent(17)
    feet = [spec.skeleton.index("Foot_L"), spec.skeleton.index("Foot_R")]
    positions = PositionDecoder(spec)

    def skate(z):
        with torch.no_grad():
            return float(foot_skate(torch.tensor(gen(G, z)[None], dtype=torch.float32), positions, feet, spec.fps))

    z1 = refine_feet(G, spec, keys, z0, None, weight=10.0, steps=30, lr=0.05, prior=1e-3)
    assert z1.shape == (N,) and np.linalg.norm(z1) == pytest.approx(np.sqrt(N))
    assert skate(z1) < skate(z0)
    # one pose held with the root standing still: nothing moves, nothing skates
    raw = spec.denormalise(np.repeat(gen(G, z0)[:1], 6, axis=0))
    for ch in ("root.vel_x", "root.vel_z", "root.yaw_rate"):
        raw[:, spec.channel(ch)] = 0.0
    still = torch.tensor(spec.normalise(raw)[None], dtype=torch.float32)
    assert float(foot_skate(still, positions, feet, spec.fps)) == pytest.approx(0.0, abs=1e-6)


# ---- the steps after the search: edges, low-pass, planted feet -----------------------------------


def test_repair_edges_extrapolates_only_the_generator_edge_frames():
    t = np.arange(T, dtype=float)[:, None]
    x = np.hstack([2.0 * t, -t]) + 0.0
    spiky = x.copy()
    spiky[[0, 1, 2, T - 3, T - 2, T - 1]] += 5.0  # the generator's jerky edge frames
    np.testing.assert_allclose(repair_edges(spiky, 0, T, 3), x)  # a line through the frames next to them
    np.testing.assert_allclose(repair_edges(spiky, 0, T, 0), spiky)
    np.testing.assert_allclose(repair_edges(spiky[3:15], 3, T, 3), spiky[3:15])  # no edge frame among them
    part = repair_edges(spiky[1:12], 1, T, 3)  # generated frames 1..11: frames 1 and 2 are edges
    np.testing.assert_allclose(part, x[1:12])
    assert first_frame(T, T, 3) == 0 and first_frame(T, 12, 3) == 3 and first_frame(T, T - 2, 3) == 1


def test_low_pass_smooths_and_keeps_a_still_pose():
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(size=(T, 3)), axis=0)
    y = low_pass(x, 0.7)
    assert np.abs(np.diff(y, n=2, axis=0)).mean() < 0.5 * np.abs(np.diff(x, n=2, axis=0)).mean()
    np.testing.assert_allclose(low_pass(np.ones((T, 2)), 0.7), 1.0)
    np.testing.assert_array_equal(low_pass(x, 0.0), x)
    for tiny in (1e-300, 5e-324, 0.049):  # scipy divided by zero at 1e-300 (a 500 from the server)
        np.testing.assert_array_equal(low_pass(x, tiny), x)
    np.testing.assert_allclose(low_pass(x, 0.05), x, atol=1e-12)  # the first std that filters: its neighbours weigh e^-200


def every_channel(spec):
    """The tiny data's spec with every channel kept (its legs never turn about some axes, so their
    channels are dropped and leg IK could not show in the features)."""
    from dataclasses import replace

    lo, hi = spec.fill - 1.0, spec.fill + 1.0
    lo[spec.keep], hi[spec.keep] = spec.lo, spec.hi
    return replace(spec, keep=np.ones_like(spec.keep), lo=lo, hi=hi)


def standing_then_swaying(spec, leave: int, enter: int):
    """(A, X, B) normalised: a figure stands with bent knees and both feet planted; through the
    transition X (eq. (1)) its root sways forward 28 cm and back, legs unchanged, so both feet slide
    with it (20 cm/s); B stands where A stood."""
    from dcmm.features import encode
    from scipy.spatial.transform import Rotation

    sk = spec.skeleton
    M = leave + T + (T - enter - 1)  # frames of the whole motion
    i = np.arange(M) - leave  # frame of X
    sway = np.where((i >= 0) & (i < T), 2.0 * np.clip(14 - np.abs(i - 14), 0, None), 0.0)  # cm
    lrot = np.zeros((M, sk.num_joints, 4))
    lrot[..., 3] = 1.0
    lpos = np.broadcast_to(sk.offsets, (M, sk.num_joints, 3)).copy()
    lpos[:, 0] = np.stack([np.zeros(M), np.full(M, 85.0), sway], axis=1)
    bend = lambda deg: Rotation.from_euler("x", deg, degrees=True).as_quat()  # noqa: E731
    for leg in ("L", "R"):
        for name, deg in ((f"UpperLeg_{leg}", -30.0), (f"LowerLeg_{leg}", 60.0), (f"Foot_{leg}", -30.0)):
            lrot[:, sk.index(name)] = bend(deg)
    x, _ = encode(spec, lrot, lpos)
    b0 = leave + T - 1 - enter  # B[enter] is X[T-1]
    return x[:T], x[leave:leave + T], x[b0:b0 + T]


def ankle_drift_cm(spec, motion: np.ndarray, frame: int) -> float:
    """Largest horizontal distance of either ankle from where it is at ``frame``."""
    from dcmm.features import decode_normalised

    lrot, lpos = decode_normalised(spec, motion)
    p = forward_kinematics(spec.skeleton.parents, lrot, lpos)[1]
    feet = [spec.skeleton.index("Foot_L"), spec.skeleton.index("Foot_R")]
    return float(np.linalg.norm((p[:, feet] - p[frame, feet])[..., [0, 2]], axis=-1).max())


def test_a_foot_planted_at_the_end_of_a_stays_put_through_the_transition(spec):
    from dcmm.evaluate import foot_sliding_fraction

    full = every_channel(spec)
    leave, enter = T - 5, 4
    a, x, b = standing_then_swaying(full, leave, enter)
    whole = lambda x: np.concatenate([a[:leave], x, b[enter + 1:]])  # noqa: E731  eq. (1)
    assert ankle_drift_cm(full, whole(x), leave - 1) > 25.0  # as generated: the feet go with the root
    y = pin_feet(full, x, a, leave, b, enter)
    assert ankle_drift_cm(full, whole(y), leave - 1) < 1.0  # pinned: within 1 cm of where A left them
    assert foot_sliding_fraction(full, x[None]) > 0.5 and foot_sliding_fraction(full, y[None]) == 0.0
    np.testing.assert_array_equal(y[[0, -1]], x[[0, -1]])  # X[0] = A[leave], X[L-1] = B[enter]
    legs = [i for i, n in enumerate(full.names) if n.split(".")[0] in ("UpperLeg_L", "LowerLeg_L", "Foot_L",
                                                                     "UpperLeg_R", "LowerLeg_R", "Foot_R")]
    others = np.setdiff1d(np.arange(full.dim), legs)
    np.testing.assert_array_equal(y[:, others], x[:, others])  # only the legs turn; the root is as it was
    # the searched transition pins them the same way, and without pinning leaves them sliding
    cfg = TransitionConfig(edge=0, smooth=0.0, blend=8.0)
    np.testing.assert_allclose(finish(full, x, 0, T, a, leave, b, enter, cfg), y)
    assert ankle_drift_cm(full, whole(finish(full, x, 0, T, a, leave, b, enter, replace(cfg, pin_feet=False))),
                          leave - 1) > 25.0


# ---- compose ------------------------------------------------------------------------------------


def search_compose_length(hold: list[bool], k: int = 2, e: int = 3) -> int:
    """Played frames per segment (eq. (1) at each join) plus T per transition."""
    n, total, start = len(hold), 0, 0
    for i in range(n - 1):
        leave = T - k - e if hold[i] else (0 if i == 0 else start)
        total += leave - start + T
        start = k + e if hold[i + 1] or i + 1 < n - 1 else T
    return total + T - start


def test_compose_lengths_and_seams(G, spec):
    zs = [latent(s) for s in (8, 9, 10)]
    for hold in ([False, False, False], [True, False, True], [True, True, True]):
        x, seams = compose(G, spec, zs, hold, cfg=FAST)
        assert x.shape == (search_compose_length(hold), spec.dim), hold
        assert seams and all(0 < s < len(x) for s in seams)
    x, seams = compose(G, spec, zs, [True, False, True], cfg=FAST)
    np.testing.assert_allclose(x[:T - 5], gen(G, zs[0])[:T - 5])  # the held first clip plays unchanged
    np.testing.assert_allclose(x[-(T - 5):], gen(G, zs[2])[5:])  # and the held last one (but their edge frames)
    one, none = compose(G, spec, zs[:1], cfg=FAST)
    np.testing.assert_allclose(one, gen(G, zs[0]))
    assert none == []
    with pytest.raises(ValueError, match="at least one"):
        compose(G, spec, [], cfg=FAST)
    with pytest.raises(ValueError, match="paper"):
        compose(G, spec, zs, cfg=TransitionConfig(via="paper"))


# ---- seam figures -------------------------------------------------------------------------------


def test_frame_changes_of_a_still_pose(G, spec):
    x = np.repeat(gen(G, latent(11))[:1], 6, axis=0)  # one pose held: the root still moves at its velocity
    ch = frame_changes(spec, x)
    assert ch.root_cm.shape == (5,)
    np.testing.assert_allclose(ch.joint_deg, 0.0, atol=1e-4)
    np.testing.assert_allclose(ch.root_cm, ch.root_cm[0], rtol=1e-6, atol=1e-9)
    jumped = x.copy()
    jumped[3:] = gen(G, latent(12))[:1]  # a different pose from frame 3 on: the change sits at step 2 -> 3
    ch2 = frame_changes(spec, jumped)
    assert ch2.joint_deg.argmax() == 2 and ch2.joint_deg[2] > 1.0
    at = seam_changes(spec, jumped, [3], radius=1)
    assert at["joint_deg"] == pytest.approx(ch2.joint_deg[2])
    assert seam_changes(spec, jumped, [1], radius=1)["joint_deg"] < 1e-3  # steps 0 -> 1 and 1 -> 2 only


# ---- command line -------------------------------------------------------------------------------


def test_cli_transition_via(G, spec, tmp_path):
    from dcmm.cli import main
    from dcmm.io.bvh import read_bvh
    from dcmm.modelfile import save_model

    model = tmp_path / "m.safetensors"
    save_model(model, "dcmm", G, spec, {"steps": 0})
    a, b = tmp_path / "a.latent.json", tmp_path / "b.latent.json"
    save_latent(a, latent(13))
    save_latent(b, latent(14))
    common = ["--model", str(model)]
    out = tmp_path / "t.bvh"
    r = subprocess.run([sys.executable, "-m", "dcmm.cli", "transition", str(a), str(b), *common, "--out", str(out)],
                       capture_output=True, text=True)  # once as a user runs it; in-process below (imports cost)
    assert r.returncode == 0, r.stderr
    assert "--via search" in r.stdout and read_bvh(out).num_frames == T
    for extra, frames in ((["--via", "paper"], T), (["--frames", "12", "--leave", "4", "--enter", "9"], 12),
                          (["--whole"], (T - 5) + T + (T - 5)), (["--whole", "--edge", "0", "--smooth", "0",
                                                                     "--free-feet"], (T - 2) + T + (T - 2))):
        assert main(["transition", str(a), str(b), *common, *extra, "--out", str(out)]) == 0
        assert read_bvh(out).num_frames == frames, extra
    r = subprocess.run([sys.executable, "-m", "dcmm.cli", "transition", str(a), str(b), *common, "--fps", "30",
                        "--out", str(out)], capture_output=True, text=True)
    written = read_bvh(out).num_frames  # resampled: what the message counts is the file's, not the model's
    assert r.returncode == 0 and written > T and f"{written} frames" in r.stdout and f"{T} at the model's" in r.stdout
    assert main(["transition", str(a), str(b), *common, "--via", "paper", "--leave", "3",
                 "--out", str(tmp_path / "bad.bvh")]) == 2
    timeline = tmp_path / "timeline.json"
    timeline.write_text(json.dumps({"mode": "transitions", "segments": [{"latent": a.name, "hold": True},
                                                                        {"latent": b.name, "hold": True}]}))
    out = tmp_path / "long.bvh"
    assert main(["compose", str(timeline), *common, "--out", str(out)]) == 0
    assert read_bvh(out).num_frames == search_compose_length([True, True])
    timeline.write_text(json.dumps({"mode": "transitions", "via": "sideways", "segments": [{"latent": a.name}]}))
    assert main(["compose", str(timeline), *common, "--out", str(out)]) == 2


def test_transition_record_is_a_dataclass():
    tr = Transition(clip=np.zeros((4, 2)), leave=1, enter=0)
    whole = tr.motion(np.ones((3, 2)), 2 * np.ones((3, 2)))
    assert whole.shape == (1 + 4 + 2, 2) and whole[0, 0] == 1 and whole[-1, 0] == 2
