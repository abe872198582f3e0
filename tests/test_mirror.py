"""Left-right mirroring (``dcmm.mirror``, ``dcmm mirror``, ``dcmm prepare --mirror``): exact in world
positions, its own inverse, the bone twists of both rig conventions, clear refusals, and prepared data
whose test split stays real."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from dcmm.data import PrepareConfig, parse_name, prepare
from dcmm.io.bvh import Motion, Skeleton, read_bvh, write_bvh
from dcmm.kinematics import forward_kinematics, motion_to_local, rotation_angle_deg
from dcmm.mirror import MIRRORED, Mirror, MirrorError, fit_mirror, mirror_local, mirror_motion, partners
from tests.tinydata import tiny_skeleton, walking_motion, write_tiny_bvh_folder

REFLECT = np.array([-1.0, 1.0, 1.0])


def behaviour_rig() -> Skeleton:
    """A rig exported with mirrored bone axes, as the shared data's: bones along +-X of their own frames,
    the right side's X pointing the other way (half turns about X between the sides)."""
    names = ["Root", "Hips", "Spine", "UpperLeg_L", "LowerLeg_L", "UpperLeg_R", "LowerLeg_R"]
    offsets = [[0, 0, 0], [0, 90, 0], [15, 0, 0], [-2, -6, 0], [40, 0, 0], [-2, 6, 0], [-40, 0, 0]]
    six = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    ends = [None, None, np.array([10.0, 0, 0]), None, np.array([40.0, 0, 0]), None, np.array([-40.0, 0, 0])]
    return Skeleton(names, np.array([-1, 0, 1, 1, 3, 1, 5]), np.array(offsets, float), [six] * 7, ends)


def random_pose(rng: np.random.Generator, sk: Skeleton, frames: int, spread: float = 0.6):
    lrot = Rotation.from_rotvec(rng.normal(0, spread, (frames * sk.num_joints, 3))).as_quat()
    lpos = np.broadcast_to(sk.offsets, (frames, sk.num_joints, 3)).copy()
    lpos[:, 0] += rng.normal(0, 50, (frames, 3))
    return lrot.reshape(frames, sk.num_joints, 4), lpos


@pytest.mark.parametrize("rig", [tiny_skeleton, behaviour_rig])
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_world_positions_are_the_reflection_of_the_other_side(rig, seed):
    sk = rig()
    lrot, lpos = random_pose(np.random.default_rng(seed), sk, 5)
    m = fit_mirror(sk, lrot)
    rot, pos = mirror_local(m, sk.parents, lrot, lpos)
    _, gpos = forward_kinematics(sk.parents, lrot, lpos)
    _, mirrored = forward_kinematics(sk.parents, rot, pos)
    assert np.allclose(mirrored, REFLECT * gpos[:, m.partner], atol=1e-9)
    back = mirror_local(m, sk.parents, rot, pos)  # mirroring twice: the motion again
    assert rotation_angle_deg(back[0], lrot).max() < 1e-6 and np.allclose(back[1], lpos)


def test_the_twists_follow_the_rigs_convention():
    # world-aligned frames (CMU, Mixamo): no turn anywhere
    sk = tiny_skeleton()
    lrot, lpos = motion_to_local(walking_motion(0))
    assert (fit_mirror(sk, lrot).signs == 1).all()
    # mirrored bone axes: the offsets fix the hips' turn; the spine's and the legs' (one child on X: a twist)
    # are left to the motion. Motion that is symmetric under either convention gets that convention back.
    sk = behaviour_rig()
    lrot, lpos = random_pose(np.random.default_rng(0), sk, 300, spread=0.3)
    i, x, y, z = (1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)
    for truth in ([i, z, y, x, x, x, x], [i, z, z, i, i, i, i]):
        m = Mirror(partners(sk), np.array(truth))
        symmetric = [np.concatenate([a, b]) for a, b in zip((lrot, lpos), mirror_local(m, sk.parents, lrot, lpos))]
        assert [tuple(s) for s in fit_mirror(sk, symmetric[0]).signs] == truth


def test_sides_are_paired_by_name():
    def rig(names, parents):
        n = len(names)
        return Skeleton(names, np.array(parents), np.zeros((n, 3)), [("Zrotation", "Xrotation", "Yrotation")] * n,
                        [None] * n)
    names = ["mixamorig:Hips", "mixamorig:LeftArm", "mixamorig:RightArm", "l_hip", "r_hip", "Hand.L", "Hand.R"]
    p = partners(rig(names, [-1, 0, 0, 0, 0, 1, 2]))
    assert [names[i] for i in p] == ["mixamorig:Hips", "mixamorig:RightArm", "mixamorig:LeftArm", "r_hip",
                                     "l_hip", "Hand.R", "Hand.L"]
    with pytest.raises(MirrorError, match="'Hand_L'.*mirrored parents"):  # a right hand on the hips
        partners(rig(["Hips", "Arm_L", "Hand_L", "Arm_R", "Hand_R"], [-1, 0, 1, 0, 0]))
    with pytest.raises(MirrorError, match="'Hand_L' is on one side but no joint is named 'Hand_R'"):
        partners(rig(["Hips", "Hand_L"], [-1, 0]))


def test_a_lopsided_skeleton_is_refused_by_name():
    sk = tiny_skeleton()
    sk.offsets[7] = [0, -48, 0]  # the right shin 20 % longer than the left
    lrot, lpos = motion_to_local(walking_motion(0))
    with pytest.raises(MirrorError, match="'UpperLeg_L'.*not the mirror image of 'UpperLeg_R'"):
        fit_mirror(sk, lrot)


def test_the_command_mirrors_a_file_and_back(tmp_path, capsys):
    from dcmm.cli import main

    src = tmp_path / "walk.bvh"
    write_bvh(src, walking_motion(3))
    assert main(["mirror", str(src), "--out", str(tmp_path / "m.bvh")]) == 0
    assert "120 frames mirrored" in capsys.readouterr().out
    assert main(["mirror", str(tmp_path / "m.bvh"), "--out", str(tmp_path / "mm.bvh")]) == 0
    a, m, mm = (read_bvh(tmp_path / n) for n in ("walk.bvh", "m.bvh", "mm.bvh"))
    assert np.allclose(mm.values, a.values, atol=1e-6) and not np.allclose(m.values, a.values, atol=1.0)
    _, g = forward_kinematics(a.skeleton.parents, *motion_to_local(a))
    _, gm = forward_kinematics(m.skeleton.parents, *motion_to_local(m))
    assert np.allclose(gm, REFLECT * g[:, partners(a.skeleton)], atol=1e-4)  # through the file's 6 decimals
    lop = walking_motion(3)
    lop.skeleton.offsets[7] = [0, -48, 0]
    write_bvh(tmp_path / "lop.bvh", lop)
    with pytest.raises(MirrorError):
        mirror_motion(read_bvh(tmp_path / "lop.bvh"))
    assert main(["mirror", str(tmp_path / "lop.bvh"), "--out", str(tmp_path / "x.bvh")]) != 0
    assert "UpperLeg_L" in capsys.readouterr().err and not (tmp_path / "x.bvh").exists()


@pytest.mark.parametrize("split", ["files", "time"])
def test_prepared_mirror_images_train_and_the_test_split_stays_real(tmp_path, split):
    write_tiny_bvh_folder(tmp_path / "bvh", 12)
    cfg = dict(split=split, dense_below=0)
    plain = prepare([tmp_path / "bvh"], PrepareConfig(**cfg), progress=False, workers=1)
    both = prepare([tmp_path / "bvh"], PrepareConfig(**cfg, mirror=True), progress=False, workers=1, spec=plain.spec)
    real_train = int((~plain.arrays["file_test"]).sum())
    assert both.summary["files_mirrored"] == real_train and both.files[len(plain.files):] == [
        f + MIRRORED for f, t in zip(plain.files, plain.arrays["file_test"]) if not t]
    test_a, test_b = plain.window_indices("test"), both.window_indices("test")
    assert np.array_equal(plain.windows(test_a), both.windows(test_b))  # the same real test windows
    train_b = both.window_indices("train")
    assert len(train_b) == 2 * len(plain.window_indices("train"))  # every training window and its mirror image
    mirrored = [both.window_source(w)[0].endswith(MIRRORED) for w in train_b]
    assert sum(mirrored) == len(plain.window_indices("train"))
    # a mirror image's window is the mirrored take's, encoded with the same spec
    from dcmm.features import encode
    from dcmm.kinematics import resample_local
    w = train_b[np.flatnonzero(mirrored)[0]]
    name, start = both.window_source(w)
    src = read_bvh(tmp_path / "bvh" / name.removesuffix(MIRRORED))
    lrot, lpos = resample_local(*motion_to_local(mirror_motion(src)), src.fps, both.spec.fps)
    x, _ = encode(both.spec, lrot, lpos)
    assert np.allclose(both.windows(np.array([w]))[0], x[start // 3:start // 3 + both.config.window], atol=1e-4)


def test_a_mirrored_takes_content_swaps_left_and_right():
    assert parse_name("dataset-2_wave-left-hand_active_032.bvh" + MIRRORED) == ("wave-right-hand", "active")
    assert parse_name("dataset-2_walk-turn-right_normal_001.bvh" + MIRRORED) == ("walk-turn-left", "normal")
    assert parse_name("dataset-2_wave-left-hand_active_032.bvh") == ("wave-left-hand", "active")
    assert parse_name("take.bvh" + MIRRORED) == ("other", "other")


def test_mirror_motion_keeps_the_skeleton_and_frame_rate():
    m = walking_motion(5, frames=40)
    out = mirror_motion(m)
    assert isinstance(out, Motion) and out.skeleton is m.skeleton and out.frame_time == m.frame_time
    assert out.values.shape == m.values.shape and out.source.endswith(MIRRORED)


def test_real_takes_mirror_exactly_down_to_one_frame(real_motions):
    for motion in real_motions(3):
        for m in (motion, Motion(motion.skeleton, motion.frame_time, motion.values[:1], motion.source),
                  Motion(motion.skeleton, motion.frame_time, motion.values[:0], motion.source)):
            out = mirror_motion(m)  # one frame: no motion to tell the root's OFFSET from its position channels
            _, g = forward_kinematics(m.skeleton.parents, *motion_to_local(m))
            _, gm = forward_kinematics(m.skeleton.parents, *motion_to_local(out))
            assert out.values.shape == m.values.shape
            assert np.allclose(gm, REFLECT * g[:, partners(m.skeleton)], atol=1e-6)
            turn = (mirror_motion(out).values - m.values + 180) % 360 - 180  # angles: the same modulo 360
            assert np.abs(turn).max(initial=0) < 1e-6


def test_mirror_and_prepare_take_a_skeleton_with_hinge_joints(tmp_path):
    """One- and two-axis rotation joints (a traceback from scipy before) go through mirror and prepare."""
    from dcmm.cli import main
    from tests.test_kinematics import HINGE_BVH

    rows = HINGE_BVH.split("Frame Time: 0.1\n")[1].splitlines()
    text = HINGE_BVH.replace("Frames: 3", "Frames: 120").split("Frame Time")[0] + "Frame Time: 0.0333333\n"
    text += "\n".join(rows[k % 3] for k in range(120)) + "\n"
    src = tmp_path / "hinge.bvh"
    src.write_text(text)
    main(["mirror", str(src), "--out", str(tmp_path / "m.bvh")])
    twice = tmp_path / "mm.bvh"
    main(["mirror", str(tmp_path / "m.bvh"), "--out", str(twice)])
    from dcmm.io.bvh import read_bvh
    np.testing.assert_allclose(read_bvh(twice).values, read_bvh(src).values, atol=1e-6)
    main(["prepare", str(src), "--out", str(tmp_path / "h.safetensors"), "--quiet", "--workers", "1"])
    assert (tmp_path / "h.safetensors").stat().st_size > 0
