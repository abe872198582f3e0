"""Rotations, forward kinematics and resampling against hand-computed cases and scipy."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from dcmm.io.bvh import parse_bvh
from dcmm.kinematics import (end_site_positions, forward_kinematics, integer_ratio, local_to_values,
                             motion_from_local, motion_to_local, quat_apply, quat_inv, quat_mul, resample_local,
                             resample_motion, rotation_angle_deg)
from tests.synthetic import make_bvh_text


def Rx(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


ELEMENTAL = {"X": Rx, "Y": Ry, "Z": Rz}

# rotation_angle_deg goes through arccos, which resolves angles near 0 only to ~2e-6 degrees
ATOL_DEG = 1e-5


def as_matrix(q):
    return Rotation.from_quat(np.reshape(q, (-1, 4))).as_matrix().reshape(np.shape(q)[:-1] + (3, 3))


CHAIN_BVH = """HIERARCHY
ROOT Root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Mid
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Tip
    {
      OFFSET 0 5 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 1 0 0
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.1
1 2 3 90 0 0 0 90 0 0 0 90
0 0 0 0 0 0 0 0 0 0 0 0
"""


def test_forward_kinematics_hand_computed_chain():
    """Root at (1,2,3) turned 90 deg about Z; Mid turned 90 deg about X; Tip 90 deg about Y.

    By hand (Rz90: x->y, y->-x; Rx90: y->z, z->-y; Ry90: z->x, x->-z):
      Mid  = (1,2,3) + Rz90 (0,10,0)            = (1,2,3) + (-10,0,0) = (-9, 2, 3)
      Tip  = Mid + Rz90 Rx90 (0,5,0)            = Mid + Rz90 (0,0,5)  = (-9, 2, 8)
      End  = Tip + Rz90 Rx90 Ry90 (1,0,0)       = Tip + Rz90 Rx90 (0,0,-1) = Tip + Rz90 (0,1,0)
                                                = Tip + (-1,0,0)      = (-10, 2, 8)
    Frame 1 is the rest pose: positions are the summed offsets.
    """
    m = parse_bvh(CHAIN_BVH)
    lrot, lpos = motion_to_local(m)
    grot, gpos = forward_kinematics(m.skeleton.parents, lrot, lpos)
    np.testing.assert_allclose(gpos[0], [[1, 2, 3], [-9, 2, 3], [-9, 2, 8]], atol=1e-12)
    np.testing.assert_allclose(gpos[1], [[0, 0, 0], [0, 10, 0], [0, 15, 0]], atol=1e-12)
    ends = end_site_positions(m.skeleton, grot, gpos)
    assert list(ends) == [2]
    np.testing.assert_allclose(ends[2][0], [-10, 2, 8], atol=1e-12)
    np.testing.assert_allclose(ends[2][1], [1, 15, 0], atol=1e-12)
    np.testing.assert_allclose(as_matrix(grot[0, 0]), Rz(90), atol=1e-12)
    np.testing.assert_allclose(as_matrix(grot[0, 1]), Rz(90) @ Rx(90), atol=1e-12)
    np.testing.assert_allclose(as_matrix(grot[0, 2]), Rz(90) @ Rx(90) @ Ry(90), atol=1e-12)
    np.testing.assert_allclose(as_matrix(grot[1]), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)


def _one_joint(order: str, angles_deg, positions=None) -> str:
    chans = " ".join(f"{a}rotation" for a in order)
    n = 3
    vals = list(angles_deg)
    if positions is not None:
        chans = "Xposition Yposition Zposition " + chans
        n = 6
        vals = list(positions) + vals
    return (f"HIERARCHY\nROOT A\n{{\n OFFSET 1 2 3\n CHANNELS {n} {chans}\n End Site\n {{\n  OFFSET 0 1 0\n }}\n}}\n"
            f"MOTION\nFrames: 1\nFrame Time: 0.0333333\n{' '.join(map(str, vals))}\n")


@pytest.mark.parametrize("order", ["ZXY", "ZYX", "XYZ", "XZY", "YXZ", "YZX"])
def test_channel_order_is_intrinsic(order):
    """Channels 'Zrotation Xrotation Yrotation' with values (z, x, y) mean R = Rz(z) Rx(x) Ry(y)."""
    angles = [30.0, -50.0, 70.0]  # in channel order
    m = parse_bvh(_one_joint(order, angles))
    assert m.skeleton.rotation_order(0) == order
    lrot, lpos = motion_to_local(m)
    want = np.eye(3)
    for axis, a in zip(order, angles):
        want = want @ ELEMENTAL[axis](a)
    np.testing.assert_allclose(as_matrix(lrot[0, 0]), want, atol=1e-12)
    scipy_q = Rotation.from_euler(order, angles, degrees=True).as_quat()
    assert rotation_angle_deg(lrot[0, 0], scipy_q) < ATOL_DEG
    extrinsic = Rotation.from_euler(order.lower(), angles, degrees=True).as_quat()
    assert rotation_angle_deg(lrot[0, 0], extrinsic) > 1.0  # the other convention would be wrong
    np.testing.assert_array_equal(lpos[0, 0], [1, 2, 3])  # no position channels: the OFFSET


def test_position_channels_override_offset():
    m = parse_bvh(_one_joint("ZXY", [0, 0, 0], positions=[5, 6, 7]))
    _, lpos = motion_to_local(m)
    np.testing.assert_array_equal(lpos[0, 0], [5, 6, 7])


def test_quaternion_helpers_match_scipy():
    rng = np.random.default_rng(0)
    a, b = Rotation.random(50, random_state=1), Rotation.random(50, random_state=2)
    np.testing.assert_allclose(np.abs(np.sum(quat_mul(a.as_quat(), b.as_quat()) * (a * b).as_quat(), -1)), 1,
                               atol=1e-12)
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(quat_apply(a.as_quat(), v), a.apply(v), atol=1e-12)
    q = a.as_quat()
    assert np.all(rotation_angle_deg(q, -q) < 1e-5)  # q and -q are the same rotation
    qz = Rotation.from_euler("z", 90, degrees=True).as_quat()
    assert rotation_angle_deg(np.array([0, 0, 0, 1.0]), qz) == pytest.approx(90.0)


def test_batched_fk_equals_frame_by_frame():
    m = parse_bvh(make_bvh_text(9, frames=12, channels=[6, 3, 3, 6, 3, 3, 3, 3, 3], orders="ZYX", seed=3))
    lrot, lpos = motion_to_local(m)
    parents = m.skeleton.parents
    grot, gpos = forward_kinematics(parents, lrot, lpos)
    for f in range(m.num_frames):
        gr, gp = forward_kinematics(parents, lrot[f], lpos[f])
        np.testing.assert_allclose(gr, grot[f], atol=1e-12)
        np.testing.assert_allclose(gp, gpos[f], atol=1e-12)
    # extra leading batch axes work too
    gr2, gp2 = forward_kinematics(parents, np.stack([lrot, lrot[::-1]]), np.stack([lpos, lpos[::-1]]))
    np.testing.assert_allclose(gp2[0], gpos, atol=1e-12)
    np.testing.assert_allclose(gp2[1], gpos[::-1], atol=1e-12)
    # and match an independent matrix implementation
    R = as_matrix(lrot)
    for f in (0, 7):
        G = [None] * len(parents)
        P = [None] * len(parents)
        for j, p in enumerate(parents):
            G[j] = R[f, j] if p < 0 else G[p] @ R[f, j]
            P[j] = lpos[f, j] if p < 0 else P[p] + G[p] @ lpos[f, j]
        np.testing.assert_allclose(np.array(P), gpos[f], atol=1e-9)
        np.testing.assert_allclose(np.array(G), as_matrix(grot[f]), atol=1e-12)


@pytest.mark.parametrize("orders", ["ZXY", "ZYX", ["XYZ", "YZX", "ZXY", "XZY", "YXZ", "ZYX"]])
def test_local_to_values_inverts_motion_to_local(orders):
    m = parse_bvh(make_bvh_text(6, frames=40, channels=[6, 3, 6, 3, 3, 3], orders=orders, amplitude=120.0,
                                seed=4))
    lrot, lpos = motion_to_local(m)
    values = local_to_values(m.skeleton, lrot, lpos)
    assert values.shape == m.values.shape
    m2 = type(m)(m.skeleton, m.frame_time, values)
    lrot2, lpos2 = motion_to_local(m2)
    assert rotation_angle_deg(lrot, lrot2).max() < ATOL_DEG
    np.testing.assert_allclose(lpos2, lpos, atol=1e-9)


def test_local_to_values_is_continuous_through_180():
    """A joint spinning through several turns gets unwrapped angles, not +-180 jumps."""
    F = 100
    yaw = np.linspace(0, 720, F)
    m = parse_bvh(_one_joint("ZXY", [0, 0, 0]))
    lrot = Rotation.from_euler("ZXY", np.stack([np.zeros(F), np.full(F, 10.0), yaw], 1), degrees=True).as_quat()
    values = local_to_values(m.skeleton, lrot[:, None], np.zeros((F, 1, 3)))
    assert np.abs(np.diff(values, axis=0)).max() < 10.0
    np.testing.assert_allclose(values[:, 2] - values[0, 2], yaw, atol=1e-6)


def _smooth_local(F, J=3, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(F)[:, None, None] / 30.0
    ang = 60 * np.sin(2 * np.pi * rng.uniform(0.2, 1.0, (1, J, 3)) * t + rng.uniform(0, 6, (1, J, 3)))
    lrot = Rotation.from_euler("ZXY", ang.reshape(-1, 3), degrees=True).as_quat().reshape(F, J, 4)
    lpos = rng.normal(size=(1, J, 3)) + 10 * t * rng.normal(size=(1, J, 3))
    return lrot, lpos


@pytest.mark.parametrize("phase", [0, 1, 2])
def test_resample_integer_ratio_is_exact_decimation(phase):
    lrot, lpos = _smooth_local(50)
    r, p = resample_local(lrot, lpos, 30.0, 10.0, phase=phase)
    np.testing.assert_array_equal(r, lrot[phase::3])
    np.testing.assert_array_equal(p, lpos[phase::3])
    # BVH frame times are printed with few digits: 0.0333333 s is still 30 fps
    r2, _ = resample_local(lrot, lpos, 1 / 0.0333333, 10.0, phase=phase)
    np.testing.assert_array_equal(r2, lrot[phase::3])


def test_integer_ratio():
    assert integer_ratio(30.0, 10.0) == 3
    assert integer_ratio(1 / 0.0333333, 10.0) == 3
    assert integer_ratio(10.0, 10.0) == 1
    assert integer_ratio(30.0, 24.0) is None
    assert integer_ratio(24.0, 10.0) is None
    assert integer_ratio(10.0, 30.0) is None


def test_resample_non_integer_ratio_slerps():
    F = 31  # exactly one second at 30 fps: 25 frames at 24 fps, the last one on the last source frame
    lrot, lpos = _smooth_local(F, seed=1)
    r, p = resample_local(lrot, lpos, 30.0, 24.0)
    assert r.shape == (25, 3, 4) and p.shape == (25, 3, 3)
    assert rotation_angle_deg(r[0], lrot[0]).max() < ATOL_DEG
    assert rotation_angle_deg(r[-1], lrot[-1]).max() < ATOL_DEG
    np.testing.assert_allclose(p[-1], lpos[-1], atol=1e-9)
    # output frame 2 is at t = 1/12 s = source frame 2.5: the slerp midpoint of frames 2 and 3
    for j in range(3):
        mid = Slerp([0.0, 1.0], Rotation.from_quat(lrot[2:4, j]))([0.5]).as_quat()[0]
        assert rotation_angle_deg(r[2, j], mid) < ATOL_DEG
        half = rotation_angle_deg(lrot[2, j], lrot[3, j]) / 2
        assert half > 0.1  # the test would notice nearest-frame sampling
        assert rotation_angle_deg(r[2, j], lrot[2, j]) == pytest.approx(half, abs=ATOL_DEG)
        assert rotation_angle_deg(r[2, j], lrot[3, j]) == pytest.approx(half, abs=ATOL_DEG)
    np.testing.assert_allclose(p[2], 0.5 * (lpos[2] + lpos[3]), atol=1e-9)
    # output frame 4 is at source frame 5 exactly
    assert rotation_angle_deg(r[4], lrot[5]).max() < ATOL_DEG
    # against scipy's Slerp over the whole clip
    t_src, t_dst = np.arange(F) / 30.0, np.arange(25) / 24.0
    for j in range(3):
        want = Slerp(t_src, Rotation.from_quat(lrot[:, j]))(np.minimum(t_dst, t_src[-1])).as_quat()
        assert rotation_angle_deg(r[:, j], want).max() < ATOL_DEG


@pytest.mark.parametrize("src,dst", [(25.0, 10.0), (30.0, 24.0), (24.0, 10.0), (1 / 0.0416667, 10.0),
                                     (29.97, 10.0), (60.0, 7.0)])
def test_resample_any_length_stays_inside_the_clip(src, dst):
    """Every clip length works (25 -> 10 fps once asked Slerp to extrapolate past the last frame)."""
    lrot, lpos = _smooth_local(160, J=1, seed=2)
    for F in range(2, 160):
        r, p = resample_local(lrot[:F], lpos[:F], src, dst)
        duration = (F - 1) / src
        assert len(r) == len(p) == int(np.floor(duration * dst + 1e-6)) + 1
        assert rotation_angle_deg(r[0], lrot[0]).max() < ATOL_DEG


def test_resample_short_and_empty_clips():
    lrot, lpos = _smooth_local(1)
    r, p = resample_local(lrot, lpos, 30.0, 24.0)
    np.testing.assert_array_equal(r, lrot)
    r, p = resample_local(lrot[:0], lpos[:0], 30.0, 10.0)
    assert r.shape == (0, 3, 4) and p.shape == (0, 3, 3)


POSITION_ONLY_BVH = """HIERARCHY
ROOT A
{
 OFFSET 0 0 0
 CHANNELS 3 Zrotation Xrotation Yrotation
 JOINT B
 {
  OFFSET 0 4 0
  CHANNELS 3 Xposition Yposition Zposition
  End Site
  {
   OFFSET 0 1 0
  }
 }
}
MOTION
Frames: 2
Frame Time: 0.0333333
10 20 30 1 2 3
0 0 0 4 5 6
"""


def test_joint_without_rotation_channels_is_identity_both_ways():
    """A joint with only position channels gets an identity rotation and keeps its positions."""
    m = parse_bvh(POSITION_ONLY_BVH)
    assert m.skeleton.rotation_order(1) is None
    lrot, lpos = motion_to_local(m)
    np.testing.assert_array_equal(lrot[:, 1], [[0, 0, 0, 1], [0, 0, 0, 1]])
    np.testing.assert_array_equal(lpos[:, 1], [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(local_to_values(m.skeleton, lrot, lpos), m.values, atol=1e-9)


def test_resample_integer_ratio_starts_at_the_first_frame_by_default():
    lrot, lpos = _smooth_local(12)
    r, p = resample_local(lrot, lpos, 30.0, 10.0)
    np.testing.assert_array_equal(r, lrot[0::3])
    np.testing.assert_array_equal(p, lpos[0::3])


def test_integer_ratio_tolerance_grows_with_the_ratio():
    """The tolerance is 1e-3 * k: 120 fps printed as 0.00833 s is 4.0016 x 30 fps (4e-4 per unit off)."""
    assert integer_ratio(1 / 0.00833, 30.0) == 4
    assert integer_ratio(4.0 * (1 + 1.5e-3), 1.0) is None  # off by 1.5e-3 per unit: outside
    # the bound itself is excluded: find a ratio exactly 1e-3 * k away from k in floating point
    for k in range(1, 200):
        r = k + 1e-3 * k
        if abs(r - k) == 1e-3 * k:
            assert integer_ratio(r, 1.0) is None
            break
    else:
        pytest.fail("no exactly representable boundary ratio found")


def test_rotation_angle_deg_normalises_and_broadcasts():
    """Non-unit quaternions are normalised, and batched inputs give one angle per quaternion pair."""
    qa = Rotation.from_euler("z", [[0.0], [30.0], [60.0]], degrees=True).as_quat()
    qb = Rotation.from_euler("z", [[90.0], [90.0], [90.0]], degrees=True).as_quat()
    np.testing.assert_allclose(rotation_angle_deg(3.0 * qa, 0.5 * qb), [90.0, 60.0, 30.0], atol=ATOL_DEG)
    np.testing.assert_allclose(rotation_angle_deg(qa[:, None], qb[None, :2]).shape, (3, 2))
    np.testing.assert_allclose(rotation_angle_deg(qa[:, None], qb[None, :2])[:, 0], [90.0, 60.0, 30.0],
                               atol=ATOL_DEG)


def test_quat_inv_undoes_the_rotation():
    q = Rotation.random(20, random_state=3).as_quat()
    assert rotation_angle_deg(quat_inv(q), Rotation.from_quat(q).inv().as_quat()).max() < ATOL_DEG
    np.testing.assert_array_equal(quat_inv(q)[:, 3], q[:, 3])  # the conjugate: the same scalar part
    np.testing.assert_allclose(quat_mul(q, quat_inv(q)), np.broadcast_to([0, 0, 0, 1.0], q.shape), atol=1e-12)


def test_motion_from_local_inverts_motion_to_local():
    m = parse_bvh(make_bvh_text(6, frames=30, channels=[6, 3, 6, 3, 3, 3], amplitude=90.0, seed=5), source="a.bvh")
    lrot, lpos = motion_to_local(m)
    back = motion_from_local(m.skeleton, lrot, lpos, 24.0, "b.bvh")
    assert back.skeleton is m.skeleton and back.frame_time == 1 / 24.0 and back.source == "b.bvh"
    lrot2, lpos2 = motion_to_local(back)
    assert rotation_angle_deg(lrot, lrot2).max() < ATOL_DEG
    np.testing.assert_allclose(lpos2, lpos, atol=1e-9)


def test_resample_motion_decimates_integer_ratios_and_slerps_others():
    m = parse_bvh(make_bvh_text(5, frames=61, frame_time=1 / 60, seed=6), source="take.bvh")
    lrot, lpos = motion_to_local(m)
    half = resample_motion(m, 30.0)
    assert half.fps == pytest.approx(30.0) and half.num_frames == 31 and half.source == "take.bvh"
    got_rot, got_pos = motion_to_local(half)
    assert rotation_angle_deg(got_rot, lrot[::2]).max() < ATOL_DEG  # every second frame, exactly
    np.testing.assert_allclose(got_pos, lpos[::2], atol=1e-9)
    odd = resample_motion(m, 24.0, source="odd")  # 60 -> 24: 2.5 source frames a step, slerp between them
    assert odd.num_frames == 25 and odd.source == "odd"
    odd_rot, _ = motion_to_local(odd)
    want = resample_local(lrot, lpos, m.fps, 24.0)[0]  # m.fps: 1 / the printed 0.0166667 s
    assert rotation_angle_deg(odd_rot, want).max() < ATOL_DEG
    assert rotation_angle_deg(odd_rot[1], lrot[2]).max() > 0.01  # frame 1 is at 2.5 source frames, not 2



HINGE_BVH = """HIERARCHY
ROOT Hips
{
	OFFSET 0 0 0
	CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
	JOINT Knee
	{
		OFFSET 0 -40 0
		CHANNELS 1 Xrotation
		JOINT Ankle
		{
			OFFSET 0 -40 0
			CHANNELS 2 Zrotation Xrotation
			End Site
			{
				OFFSET 0 0 10
			}
		}
	}
}
MOTION
Frames: 3
Frame Time: 0.1
0 90 0 10 5 -3 30 0 0
1 90 0 11 4 -2 45 -20 15
2 90 0 12 3 -1 60 35 120
"""


def test_hinges_of_one_or_two_rotation_channels_convert_both_ways():
    """A joint with one or two rotation channels (as three.js and Blender read them) rotates about those
    axes only, in the file's order, and converts back to exactly its channels."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from dcmm.io.bvh import parse_bvh
    from dcmm.kinematics import local_to_values, motion_to_local

    m = parse_bvh(HINGE_BVH)
    assert m.skeleton.euler_order(1) == "XYZ" and m.skeleton.euler_order(2) == "ZXY"
    lrot, lpos = motion_to_local(m)
    want_knee = Rotation.from_euler("X", m.values[:, 6:7], degrees=True)
    want_ankle = Rotation.from_euler("ZX", m.values[:, 7:9], degrees=True)
    assert (Rotation.from_quat(lrot[:, 1]) * want_knee.inv()).magnitude().max() < 1e-9
    assert (Rotation.from_quat(lrot[:, 2]) * want_ankle.inv()).magnitude().max() < 1e-9
    np.testing.assert_allclose(local_to_values(m.skeleton, lrot, lpos), m.values, atol=1e-9)
