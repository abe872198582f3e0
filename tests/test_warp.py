"""Exact keys (dcmm.search.warp): the offset curve, and keys met in the written BVH at every export rate.

Keys come from a synthetic clip the tiny generator never saw, one of them edited by 40 degrees on
three joints, at a source frame between the model's 10 fps frames; the written BVH is read back and
its rotations compared with the source file's.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dcmm.io.bvh import read_bvh, write_bvh
from dcmm.kinematics import forward_kinematics, local_to_values, motion_to_local, rotation_angle_deg
from dcmm.models import Generator, GeneratorConfig
from dcmm.search.warp import blend, offset_curve, root_state
from tests.tinydata import tiny_dataset, walking_motion

N, T = 8, 30
EDITED = ("Spine", "Head", "UpperLeg_R")  # joints of the key turned by 40 degrees


# ---- the offset curve ---------------------------------------------------------------------------


def test_offset_curve_meets_every_offset_without_overshoot():
    rng = np.random.default_rng(0)
    for trial in range(20):
        F = int(rng.integers(10, 80))
        frames = sorted(set(rng.integers(0, F, int(rng.integers(1, 6))).tolist()))
        offsets = rng.normal(0, 1, (len(frames), 3)) * rng.choice([0.01, 1.0, 100.0])
        d = offset_curve(F, frames, offsets, fade=8.0)
        assert np.allclose(d[frames], offsets, atol=1e-12)
        lo, hi = np.minimum(offsets.min(0), 0), np.maximum(offsets.max(0), 0)
        assert np.all(d >= lo - 1e-9) and np.all(d <= hi + 1e-9)  # convex combinations: no overshoot
    # Close keys with opposite offsets (where a cubic spline overshoots): still bounded.
    d = offset_curve(40, [10, 11, 12], np.array([[1.0], [-1.0], [1.0]]), fade=10.0)
    assert np.abs(d).max() == pytest.approx(1.0)


def test_offset_curve_fades_out_and_is_smooth():
    d = offset_curve(100, [40, 60], np.array([[1.0], [2.0]]), fade=10.0)[:, 0]
    assert np.all(d[:30] == 0) and np.all(d[71:] == 0) and d[35] > 0 and d[65] > 0
    # C2 kernel: s'(0) = s'(1) = s''(0) = s''(1) = 0, so no kink at the keys or the fade's ends.
    u = np.array([0.0, 1.0])
    h = 1e-5
    assert np.allclose((blend(u + h) - blend(u - h)) / (2 * h), 0, atol=1e-6)
    # The smooth kernel's third differences (jerk) stay below the linear kernel's kinks.
    lin = offset_curve(100, [40, 60], np.array([[1.0], [2.0]]), fade=10.0, kernel="linear")[:, 0]
    assert np.abs(np.diff(d, 3)).max() < np.abs(np.diff(lin, 3)).max()
    with pytest.raises(ValueError, match="kernel"):
        blend(u, "cubic")


# ---- keys met in the written BVH ----------------------------------------------------------------


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A tiny model file, and a source BVH (30 fps, never seen) whose frame 37 is edited by 40 deg."""
    from dcmm.modelfile import save_model

    tmp = tmp_path_factory.mktemp("warp")
    spec = tiny_dataset(tmp).spec
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=N, frames=T, pose_dim=spec.dim, widths=(16, 16, 8, 8, 8))).eval()
    model = tmp / "m.safetensors"
    save_model(model, "dcmm", G, spec, {"steps": 0})
    src = walking_motion(77, 120)
    lrot, lpos = motion_to_local(src)
    for k, name in enumerate(EDITED):  # an animator's edit: 40 degrees about a different axis per joint
        j = src.skeleton.index(name)
        axis = np.eye(3)[k]
        lrot[37, j] = (Rotation.from_rotvec(np.radians(40.0) * axis) * Rotation.from_quat(lrot[37, j])).as_quat()
    src.values = local_to_values(src.skeleton, lrot, lpos)
    path = tmp / "source.bvh"
    write_bvh(path, src)
    return spec, model, path, tmp


def _keypose(capsys, model, out, *args) -> dict:
    return _keypose_and_err(capsys, model, out, *args)[0]


def _keypose_and_err(capsys, model, out, *args) -> tuple[dict, str]:
    from dcmm.cli import main

    assert main(["keypose", "--model", str(model), "--json", "--method", "fast", "--grad-steps", "15",
                 "--screen", "32", "--out", str(out), *map(str, args)]) == 0
    r = capsys.readouterr()
    return json.loads(r.out), r.err


def _errors(spec, out, src, pairs, joints=None):
    """Per (output frame, source frame): largest rotation error (deg) over the joints, root tilt
    and height error (cm), comparing the written BVH with the source file."""
    lr, lp = motion_to_local(read_bvh(out))
    sr, sp = motion_to_local(read_bvh(src))
    js = joints if joints is not None else spec.joints
    _, t_out, p_out = root_state(spec, lr, lp)
    _, t_src, p_src = root_state(spec, sr, sp)
    rows = []
    for fo, fs in pairs:
        rot = float(rotation_angle_deg(lr[fo, js], sr[fs, js]).max())
        rows.append((rot, float(rotation_angle_deg(t_out[fo], t_src[fs])), abs(p_out[fo, 1] - p_src[fs, 1])))
    return rows


@pytest.mark.parametrize("fps,cleanup", [(10, False), (30, False), (60, False), (30, True)])
def test_keys_hold_in_the_written_bvh(setup, tmp_path, capsys, fps, cleanup):
    spec, model, src, _ = setup
    out = tmp_path / "out.bvh"
    source_frames = [10, 37, 95]  # 37: the edited pose, between the model's 10 fps frames (30 fps file)
    args = [a for f in source_frames for a in ("--key", f"{src}:{f}")] + ["--fps", fps] + (["--cleanup"] if cleanup else [])
    rep = _keypose(capsys, model, out, *args)
    warp = rep["warp"]
    assert read_bvh(out).fps == pytest.approx(fps, rel=1e-4)
    frames = [k["frame"] for k in warp["keys"]]
    assert frames == [round(f * fps / spec.fps) for f in rep["key_frames"]]
    assert rep["key_frames"] == sorted(rep["key_frames"])  # in the order given (the default)
    for rot, tilt, height in _errors(spec, out, src, list(zip(frames, source_frames))):
        assert rot < 0.01 and tilt < 0.01 and height < 1e-3
    assert all(k["error_after_deg"] < 0.01 for k in warp["keys"])
    edited = warp["keys"][1]
    assert edited["error_before_deg"] > 1.0 and edited["max_offset_deg"] > 5.0  # the generator missed it
    assert np.isfinite(warp["jerk_added_pct"])
    raw = tmp_path / "raw.bvh"
    rep_raw = _keypose(capsys, model, raw, *args, "--no-exact")
    assert rep_raw["warp"] is None
    assert max(r[0] for r in _errors(spec, raw, src, list(zip(frames, source_frames)))) > 1.0  # can fail


def test_partial_keys_pin_their_joints_only(setup, tmp_path, capsys):
    spec, model, src, _ = setup
    out, raw = tmp_path / "out.bvh", tmp_path / "raw.bvh"
    args = ["--key", f"{src}:37", "--joints", "Spine", "Head", "--fps", 30]
    rep = _keypose(capsys, model, out, *args)
    _keypose(capsys, model, raw, *args, "--no-exact")
    f = rep["warp"]["keys"][0]["frame"]
    sk = spec.skeleton
    pinned = [sk.index("Spine"), sk.index("Head")]
    assert _errors(spec, out, src, [(f, 37)], pinned)[0][0] < 0.01
    lr, lp = motion_to_local(read_bvh(out))
    rr, rp = motion_to_local(read_bvh(raw))
    free = [j for j in range(sk.num_joints) if j not in pinned]
    assert np.allclose(rotation_angle_deg(lr[:, free], rr[:, free]), 0, atol=1e-4)  # the rest is untouched
    assert np.allclose(lp, rp, atol=1e-6)
    assert rotation_angle_deg(lr[:, pinned], rr[:, pinned]).max() > 1.0


def test_position_keys_root_and_ik(setup, tmp_path, capsys):
    spec, model, src, _ = setup
    raw = tmp_path / "raw.bvh"
    base = ["--key", f"{src}:37"]
    rep = _keypose(capsys, model, raw, *base, "--no-exact")
    f = rep["key_frames"][0]
    lr, lp = motion_to_local(read_bvh(raw))
    gp = forward_kinematics(spec.skeleton.parents, lr, lp)[1]
    foot, hips = spec.skeleton.index("Foot_L"), spec.skeleton.index("Hips")
    g = 12 if abs(12 - f) > 2 else 20  # a frame of its own
    foot_target = gp[g, foot] + np.array([3.0, 2.0, -2.0])  # within reach: the leg is bent
    hips_target = gp[g + 4, hips] + np.array([5.0, -1.0, 4.0])
    far = gp[g, foot] + np.array([0, -300.0, 0])  # out of reach
    out = tmp_path / "out.bvh"
    xyz = lambda p: ",".join(f"{v:.6f}" for v in p)  # noqa: E731
    rep = _keypose(capsys, model, out, *base, "--pos", f"Foot_L:{g}:{xyz(foot_target)}",
                   "--pos", f"Hips:{g + 4}:{xyz(hips_target)}")
    lr, lp = motion_to_local(read_bvh(out))
    gp = forward_kinematics(spec.skeleton.parents, lr, lp)[1]
    assert np.linalg.norm(gp[g, foot] - foot_target) < 0.1
    assert np.linalg.norm(gp[g + 4, hips] - hips_target) < 1e-3
    assert _errors(spec, out, src, [(rep["warp"]["keys"][0]["frame"], 37)])[0][0] < 0.01  # the pose key still holds
    rep, err = _keypose_and_err(capsys, model, out, *base, "--pos", f"Foot_L:{g}:{xyz(far)}")
    assert rep["warp"]["keys"][1]["position_after_cm"] > 100  # the distance left is reported
    assert f"warning: key Foot_L@{g} is not met:" in err and "out of the skeleton's reach" in err, err  # and said
    assert "warning" not in _keypose_and_err(capsys, model, out, *base, "--pos", f"Foot_L:{g}:{xyz(foot_target)}")[1]


def test_timed_keys_on_one_frame_are_refused(setup, tmp_path, capsys):
    """Two whole-pose keys @10 (or @10 and @14 at 1 fps: one output frame) were accepted and one of them
    missed by 80 degrees; keys of other joints may share a frame."""
    from dcmm.cli import main

    spec, model, src, _ = setup
    base = ["keypose", "--model", str(model), "--method", "fast", "--grad-steps", "5", "--out", str(tmp_path / "o.bvh")]
    assert main(base + ["--key", f"{src}:10@10", "--key", f"{src}:95@10"]) == 2
    assert "both hold at frame 10 and count the same joints" in capsys.readouterr().err
    assert main(base + ["--key", f"{src}:10@10", "--key", f"{src}:95@14", "--fps", "1"]) == 2
    assert "both hold at output frame 1 at 1 fps" in capsys.readouterr().err
    assert main(base + ["--key", f"{src}:10@10", "--key", f"{src}:95@14", "--fps", "30"]) == 0
    for name in ("Head", "UpperLeg_L"):  # two keys of other joints at one frame: both can hold
        (tmp_path / f"{name}.json").write_text(json.dumps({"pose": [0.0] * spec.dim, "frame": 10, "joints": [name]}))
    assert main(base + ["--key", str(tmp_path / "Head.json"), "--key", str(tmp_path / "UpperLeg_L.json")]) == 0


def test_search_flags_without_effect_or_in_contradiction_are_refused(setup, tmp_path, capsys):
    from dcmm.cli import main

    spec, model, src, _ = setup
    base = ["keypose", "--model", str(model), "--key", f"{src}:10", "--out", str(tmp_path / "o.bvh")]
    assert main(base + ["--method", "fast", "--popsize", "300", "--diagonal"]) == 2
    assert "popsize, diagonal set the CMA-ES search, which method 'fast' does not run" in capsys.readouterr().err
    assert main(base + ["--any-order", "--ordered"]) == 2
    assert "ordered and any_order contradict each other" in capsys.readouterr().err
    assert main(base + ["--method", "paper", "--popsize", "6", "--max-iter", "3"]) == 0


def test_pose_vector_keys_hold_as_decoded(setup, tmp_path, capsys):
    """A pose .json key (normalised values, no source frame) holds as its decoded pose, values outside
    the training range included."""
    from dcmm.features import decode_normalised, encode_motion

    spec, model, src, _ = setup
    pose = encode_motion(spec, read_bvh(src))[0][12].copy()
    pose[spec.channel("Spine.X") if "Spine.X" in spec.names else 6] += 1.5  # beyond the training range [-1, 1]
    key = tmp_path / "pose.json"
    key.write_text(json.dumps({"pose": pose.tolist()}))
    out = tmp_path / "out.bvh"
    rep = _keypose(capsys, model, out, "--key", key, "--fps", 60)
    f = rep["warp"]["keys"][0]["frame"]
    target = decode_normalised(spec, pose[None])[0][0]
    lr, _ = motion_to_local(read_bvh(out))
    assert rotation_angle_deg(lr[f, spec.joints], target[spec.joints]).max() < 0.01
    assert rep["warp"]["keys"][0]["error_before_deg"] > 0.1
