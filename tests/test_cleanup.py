"""Foot-contact clean-up (dcmm.cleanup): two-bone IK on hand-built legs and pinning on synthetic clips."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dcmm.cleanup import (CleanupConfig, NoLegChainWarning, clean_foot_contacts, clean_motion, clean_runs,
                          detect_contacts, find_leg_chains, pinned_targets)
from dcmm.legik import LegChain, solve_leg_ik, two_bone_positions
from dcmm.io.bvh import Skeleton
from dcmm.kinematics import forward_kinematics, motion_from_local, motion_to_local, quat_apply, rotation_angle_deg
from tests.tinydata import tiny_skeleton

FPS = 10.0


def leg_skeleton() -> Skeleton:
    """Hips > UpperLeg_L > LowerLeg_L > Foot_L > Toes_L with bones along local +X, like the real data."""
    names = ["Hips", "UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L"]
    offsets = np.array([[0, 90, 0], [-2.2, -6.5, 0], [39.08, 0, 0], [40.99, 0, 0], [11.75, 0, 0]], float)
    chans = [("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")]
    chans += [("Zrotation", "Xrotation", "Yrotation")] * 4
    return Skeleton(names=names, parents=np.array([-1, 0, 1, 2, 3]), offsets=offsets, channels=chans,
                    end_sites=[None, None, None, None, np.zeros(3)])


def random_leg_poses(n: int, seed: int, knee_deg=(5.0, 120.0)):
    """(n, 5, 4), (n, 5, 3) poses with random root, hip, foot rotations and a knee bent about local Z."""
    rng = np.random.default_rng(seed)
    sk = leg_skeleton()
    lrot = Rotation.random(n * 5, random_state=seed).as_quat().reshape(n, 5, 4)
    lrot[:, 2] = Rotation.from_euler("z", rng.uniform(*knee_deg, (n, 1)), degrees=True).as_quat()
    lpos = np.broadcast_to(sk.offsets, (n, 5, 3)).copy()
    return sk, lrot, lpos


def leg_chain() -> LegChain:
    return LegChain(hip=1, knee=2, ankle=3, toe=4)


def random_targets(gpos: np.ndarray, lo: float, hi: float, seed: int) -> np.ndarray:
    """(n, 3) points at a random distance in [lo, hi] from each pose's hip, in random directions."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(len(gpos), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return gpos[:, 1] + d * rng.uniform(lo, hi, (len(gpos), 1))


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# --------------------------------------------------------------------------------------------
# Two-bone IK


def test_ik_reaches_reachable_targets_and_keeps_bones_and_foot():
    sk, lrot, lpos = random_leg_poses(200, seed=0)
    grot, gpos = forward_kinematics(sk.parents, lrot, lpos)
    l1, l2 = np.linalg.norm(sk.offsets[2]), np.linalg.norm(sk.offsets[3])
    target = random_targets(gpos, abs(l1 - l2) + 1.0, l1 + l2 - 0.5, seed=1)
    out = solve_leg_ik(sk.parents, lrot, lpos, leg_chain(), target)
    grot2, gpos2 = forward_kinematics(sk.parents, out, lpos)
    assert np.abs(gpos2[:, 3] - target).max() < 1e-6  # cm
    assert np.allclose(np.linalg.norm(gpos2[:, 2] - gpos2[:, 1], axis=-1), l1, atol=1e-9)
    assert np.allclose(np.linalg.norm(gpos2[:, 3] - gpos2[:, 2], axis=-1), l2, atol=1e-9)
    assert np.allclose(gpos2[:, :2], gpos[:, :2])  # root and hip do not move
    assert rotation_angle_deg(grot2[:, 3], grot[:, 3]).max() < 1e-4  # foot world rotation kept
    assert np.array_equal(out[:, [0, 4]], lrot[:, [0, 4]])  # root and toe locals untouched


def perp(v, axis):
    """Part of ``v`` perpendicular to unit ``axis``."""
    return v - np.sum(v * axis, axis=-1, keepdims=True) * axis


def test_ik_keeps_the_bending_plane_and_the_knee_a_hinge():
    sk, lrot, lpos = random_leg_poses(200, seed=2)
    grot, gpos = forward_kinematics(sk.parents, lrot, lpos)
    target = random_targets(gpos, 20.0, 75.0, seed=3)
    out = solve_leg_ik(sk.parents, lrot, lpos, leg_chain(), target)
    grot2, gpos2 = forward_kinematics(sk.parents, out, lpos)
    hip, knee0, knee1 = gpos[:, 1], gpos[:, 2], gpos2[:, 2]
    pole = unit(perp(knee0 - hip, unit(gpos[:, 3] - hip)))  # where the knee points, seen from the leg's axis
    u = unit(target - hip)
    normal = unit(np.cross(u, pole))  # plane of the hip-target line and the pole
    assert np.abs(np.sum((knee1 - hip) * normal, axis=-1)).max() < 1e-6
    assert (np.sum(perp(knee1 - hip, u) * pole, axis=-1) > 0).all()  # bends the same way as before
    # hinge: the bending-plane normal, seen from the upper leg, does not move
    n0 = unit(np.cross(gpos[:, 3] - hip, knee0 - hip))
    n1 = unit(np.cross(gpos2[:, 3] - hip, knee1 - hip))
    inv = lambda q: q * np.array([-1, -1, -1, 1.0])  # noqa: E731
    assert np.abs(quat_apply(inv(grot[:, 1]), n0) - quat_apply(inv(grot2[:, 1]), n1)).max() < 1e-6


def test_ik_never_bends_a_nearly_straight_knee_backwards():
    """A standing leg (knee bent 3 deg) whose ankle moves 5 cm the way the knee points: the knee
    lies behind the new hip-ankle line, so a pole at the old knee position would bend it backwards."""
    sk, lrot, lpos = random_leg_poses(100, seed=7, knee_deg=(3.0, 3.0))
    grot, gpos = forward_kinematics(sk.parents, lrot, lpos)
    hip, knee0, ankle0 = gpos[:, 1], gpos[:, 2], gpos[:, 3]
    bend = unit(perp(knee0 - hip, unit(ankle0 - hip)))
    target = ankle0 + 5.0 * bend - 5.0 * unit(ankle0 - hip)  # and 5 cm up the leg: reachable
    assert (np.sum(perp(knee0 - hip, unit(target - hip)) * bend, axis=-1) < 0).all()  # the trap
    _, gpos2 = forward_kinematics(sk.parents, solve_leg_ik(sk.parents, lrot, lpos, leg_chain(), target), lpos)
    assert np.abs(gpos2[:, 3] - target).max() < 1e-6
    assert (np.sum(perp(gpos2[:, 2] - hip, unit(target - hip)) * bend, axis=-1) > 0).all()


def test_ik_unreachable_target_gives_a_straight_leg_pointing_at_it():
    sk, lrot, lpos = random_leg_poses(100, seed=4)
    grot, gpos = forward_kinematics(sk.parents, lrot, lpos)
    l1, l2 = np.linalg.norm(sk.offsets[2]), np.linalg.norm(sk.offsets[3])
    target = random_targets(gpos, 1.2 * (l1 + l2), 3.0 * (l1 + l2), seed=5)
    out = solve_leg_ik(sk.parents, lrot, lpos, leg_chain(), target)
    assert np.isfinite(out).all()
    _, gpos2 = forward_kinematics(sk.parents, out, lpos)
    hip, knee, ankle = gpos2[:, 1], gpos2[:, 2], gpos2[:, 3]
    assert np.allclose(np.linalg.norm(ankle - hip, axis=-1), l1 + l2, atol=1e-6)  # fully stretched
    assert np.abs(unit(knee - hip) - unit(target - hip)).max() < 1e-6
    assert np.abs(unit(ankle - hip) - unit(target - hip)).max() < 1e-6


def test_ik_from_a_straight_leg_bends_towards_the_toes_without_nan():
    sk, lrot, lpos = random_leg_poses(50, seed=6, knee_deg=(0.0, 0.0))  # knee exactly straight
    grot, gpos = forward_kinematics(sk.parents, lrot, lpos)
    target = gpos[:, 1] + 0.8 * (gpos[:, 3] - gpos[:, 1])  # pull the ankle towards the hip
    out = solve_leg_ik(sk.parents, lrot, lpos, leg_chain(), target)
    assert np.isfinite(out).all()
    _, gpos2 = forward_kinematics(sk.parents, out, lpos)
    assert np.abs(gpos2[:, 3] - target).max() < 1e-6
    u = unit(target - gpos[:, 1])
    toe_dir = perp(gpos[:, 4] - gpos[:, 3], u)
    assert (np.sum(perp(gpos2[:, 2] - gpos[:, 1], u) * toe_dir, axis=-1) > 0).all()  # knee goes the toes' way


def test_two_bone_positions_clamps_too_close_and_too_far():
    a, c = np.zeros((2, 3)), np.array([[0, -70.0, 0], [0, -70.0, 0]])
    pole = np.array([[0, 0, 1.0], [0, 0, 1.0]])
    target = np.array([[0, -1e-12, 0], [0, -500.0, 0]])  # at the hip / far below it
    knee, ankle, normal = two_bone_positions(a, c, pole, target, np.array([40.0, 40]), np.array([38.0, 38]))
    assert np.isfinite(knee).all() and np.isfinite(ankle).all() and np.isfinite(normal).all()
    assert np.allclose(np.linalg.norm(ankle, axis=-1), [2.0, 78.0])  # folded |l1 - l2|, straight l1 + l2
    assert np.allclose(np.linalg.norm(knee, axis=-1), 40.0)


# --------------------------------------------------------------------------------------------
# Contacts


def test_clean_runs_fills_one_frame_gaps_and_drops_flickers():
    m = np.array([0, 1, 0, 0, 1, 1, 0, 1, 1, 0, 0, 1, 0], bool)
    out = clean_runs(m, min_len=2, max_gap=1)
    assert out.astype(int).tolist() == [0, 0, 0, 0, 1, 1, 1, 1, 1, 0, 0, 0, 0]
    edge = clean_runs(np.array([0, 1, 1, 1], bool), 2, 1)  # a gap at the clip's start is not between runs
    assert edge.astype(int).tolist() == [0, 1, 1, 1]


def test_find_leg_chains_prefers_feet_with_toes_and_handles_none():
    assert find_leg_chains(leg_skeleton()) == [leg_chain()]
    tiny = find_leg_chains(tiny_skeleton())  # feet without toe joints: End Sites play the toes
    assert [(c.hip, c.knee, c.ankle, c.toe) for c in tiny] == [(3, 4, 5, -1), (6, 7, 8, -1)]
    sk = leg_skeleton()
    sk.names = ["Hips", "A", "B", "C", "D"]
    assert find_leg_chains(sk) == []


def sliding_clip(T: int = 40, drift: float = 0.5):
    """Tiny-skeleton clip at 10 fps: the left foot swings (frames 0-9, 30-39) and is planted in
    between while the root drifts sideways ``drift`` cm per frame, so the planted foot slides.
    The right leg is held high (never in contact)."""
    sk = tiny_skeleton()
    t = np.arange(T)
    swing = (t < 10) | (t >= 30)
    lift = np.where(swing, np.sin(np.pi * np.where(t < 10, t + 1, t - 29) / 11) ** 2, 0.0)
    lrot = np.zeros((T, sk.num_joints, 4))
    lrot[..., 3] = 1.0
    lpos = np.broadcast_to(sk.offsets, (T, sk.num_joints, 3)).copy()
    lpos[:, 0] = np.stack([np.cumsum(np.where(swing, 0.0, drift)), np.full(T, 85.0),
                           np.cumsum(np.where(swing, 8.0, 0.0))], axis=1)
    x = lambda deg: Rotation.from_euler("x", np.broadcast_to(deg, (T,))[:, None], degrees=True).as_quat()  # noqa: E731
    hip, knee = -10 - 30 * lift, 20 + 50 * lift
    lrot[:, 3], lrot[:, 4], lrot[:, 5] = x(hip), x(knee), x(-(hip + knee))  # left foot kept flat
    lrot[:, 6], lrot[:, 7], lrot[:, 8] = x(-70.0), x(90.0), x(-20.0)
    return sk, lrot, lpos


def jumps(lrot: np.ndarray) -> np.ndarray:
    """(T - 1, J) degrees each local rotation turns between consecutive frames."""
    return rotation_angle_deg(lrot[1:], lrot[:-1])


def test_detect_contacts_finds_the_planted_phase():
    sk, lrot, lpos = sliding_clip()
    c = detect_contacts(sk, lrot, lpos, FPS)
    assert c.shape == (40, 2) and c.dtype == bool
    assert c[11:29, 0].all() and not c[2:8, 0].any() and not c[32:38, 0].any()
    assert not c[:, 1].any()  # the raised foot
    slow = detect_contacts(sk, lrot, lpos, FPS, CleanupConfig(contact_speed=10.0))  # the drift is 5 cm/s
    assert slow[11:29, 0].all()
    assert not detect_contacts(sk, lrot, lpos, FPS, CleanupConfig(contact_speed=4.0))[:, 0].any()


def test_cleanup_pins_the_sliding_foot_smoothly():
    sk, lrot, lpos = sliding_clip()
    lrot0, lpos0 = lrot.copy(), lpos.copy()
    cfg = CleanupConfig(blend=3)
    contact = detect_contacts(sk, lrot, lpos, FPS, cfg)[:, 0]
    new_rot, new_pos = clean_foot_contacts(sk, lrot, lpos, FPS, cfg)
    assert np.array_equal(lrot, lrot0) and np.array_equal(lpos, lpos0)  # inputs untouched
    assert new_rot is not lrot and new_pos is not lpos and np.array_equal(new_pos, lpos)
    grot0, gpos0 = forward_kinematics(sk.parents, lrot, lpos)
    grot1, gpos1 = forward_kinematics(sk.parents, new_rot, new_pos)
    on = np.flatnonzero(contact)
    before = np.ptp(gpos0[on, 5][:, [0, 2]], axis=0).max()
    after = np.linalg.norm(gpos1[on, 5][:, [0, 2]] - gpos1[on[0], 5, [0, 2]], axis=-1).max()
    assert before > 5.0 and after < 0.5  # cm of horizontal ankle motion during the contact
    assert rotation_angle_deg(grot1[:, 5], grot0[:, 5]).max() < 1e-4  # foot world rotation kept
    far = np.ones(len(lrot), bool)
    for t in on:
        far[max(t - cfg.blend, 0):t + cfg.blend + 1] = False
    assert far.sum() > 10 and np.array_equal(new_rot[far], lrot[far])  # untouched outside blend zones
    changed = np.abs(new_rot - lrot).max(axis=(0, 2)) > 0
    assert changed.tolist() == [False] * 3 + [True] * 3 + [False] * 3  # only the left leg's joints
    assert (jumps(new_rot) < jumps(lrot) + 3.0).all()  # degrees, per frame and joint: no pops
    assert np.isfinite(new_rot).all()


def test_cleanup_without_blending_pops():
    """The blend test above can fail: without blending the correction lands in one frame."""
    sk, lrot, lpos = sliding_clip()
    new_rot, _ = clean_foot_contacts(sk, lrot, lpos, FPS, CleanupConfig(blend=0))
    assert (jumps(new_rot) > jumps(lrot) + 3.0).any()


def test_leash_limits_how_far_a_gliding_foot_is_held_back():
    sk, lrot, lpos = sliding_clip()  # the ankle slides 10 cm during the contact
    new_rot, _ = clean_foot_contacts(sk, lrot, lpos, FPS, CleanupConfig(max_shift=3.0))
    p0 = forward_kinematics(sk.parents, lrot, lpos)[1][:, 5, [0, 2]]
    p1 = forward_kinematics(sk.parents, new_rot, lpos)[1][:, 5, [0, 2]]
    shift = np.linalg.norm(p1 - p0, axis=-1)
    assert 2.9 < shift.max() < 3.0 + 1e-6  # held back, but never more than the leash
    assert np.linalg.norm(p1[12:16] - p1[12], axis=-1).max() < 0.5  # planted until the leash is taut


def test_cleanup_leaves_feet_that_barely_slide_alone():
    sk, lrot, lpos = sliding_clip(drift=0.05)  # 1 cm over the contact: below min_slide
    assert detect_contacts(sk, lrot, lpos, FPS)[15, 0]
    assert np.array_equal(clean_foot_contacts(sk, lrot, lpos, FPS, CleanupConfig(min_slide=2.0))[0], lrot)
    assert not np.array_equal(clean_foot_contacts(sk, lrot, lpos, FPS, CleanupConfig(min_slide=0.5))[0], lrot)


def test_cleanup_leaves_clips_without_contacts_and_skeletons_without_legs_alone():
    sk, lrot, lpos = sliding_clip()
    out, _ = clean_foot_contacts(sk, lrot, lpos, FPS, CleanupConfig(contact_speed=1.0))
    assert np.array_equal(out, lrot)
    sk.names = [n.replace("Foot", "Paw") for n in sk.names]
    with pytest.warns(NoLegChainWarning):
        out, pos = clean_foot_contacts(sk, lrot, lpos, FPS)
    assert np.array_equal(out, lrot) and np.array_equal(pos, lpos) and out is not lrot
    assert detect_contacts(sk, lrot, lpos, FPS).shape == (40, 0)


def test_pinned_targets_hand_over_from_ankle_to_toe_without_a_jump():
    T = 8
    ankle = np.stack([np.linspace(0, 7, T), np.full(T, 8.0), np.zeros(T)], axis=1)  # slides 1 cm/frame
    toe = ankle + np.array([0, -6.0, 10.0])
    ankle[5:, 1] += [2.0, 4.0, 6.0]  # heel lifts: the foot turns about the toe
    toe[5:, 2] -= [0.5, 1.0, 1.5]
    pivot = np.zeros(T, bool)
    pivot[5:] = True
    target = pinned_targets(ankle, toe, pivot, [(1, 7)], CleanupConfig())
    assert np.isnan(target[0]).all()
    assert np.allclose(target[1:5], [1.0, 8.0, 0.0])  # ankle planted where the contact began
    planted_toe = target[5:] + (toe - ankle)[5:]  # toe planted where it was at the hand-over
    assert np.allclose(planted_toe, planted_toe[0]) and np.allclose(planted_toe[0], target[4] + (toe - ankle)[4])


def test_blend_zones_take_one_correction_per_frame():
    from dcmm.cleanup import _blend_zones
    zones = _blend_zones([(0, 4), (8, 12)], T=20, blend=3)  # a 3-frame gap between two contacts
    frames = [t for t, _, _ in zones]
    assert len(frames) == len(set(frames))  # never two corrections stacked on one frame
    assert all(0 < w < 1 for _, _, w in zones)


@pytest.mark.filterwarnings("ignore:Gimbal lock")  # the flat foot's Euler angles in the BVH values
def test_clean_motion_is_the_clean_up_of_a_bvh_motion_at_its_rate():
    sk, lrot, lpos = sliding_clip()
    motion = motion_from_local(sk, lrot, lpos, FPS, "take.bvh")
    clean = clean_motion(motion, source="take (clean)")
    assert clean.skeleton is sk and clean.fps == pytest.approx(FPS) and clean.source == "take (clean)"
    want, _ = clean_foot_contacts(sk, *motion_to_local(motion), FPS)
    got, got_pos = motion_to_local(clean)
    assert rotation_angle_deg(got, want).max() < 1e-5 and rotation_angle_deg(got, lrot).max() > 1.0  # it pinned
    np.testing.assert_allclose(got_pos, lpos, atol=1e-9)
    assert clean_motion(motion).source == "take.bvh"



def test_cleaning_within_fixed_frames_pins_feet_to_them():
    """Only frames lo..hi-1 change; a contact reaching the fixed frames stays where they hold the foot."""
    from dcmm.cleanup import clean_foot_contacts_within

    sk, lrot, lpos = sliding_clip()  # left foot planted on frames ~10-29 while the root drifts 0.5 cm/frame
    ankle = lambda r: forward_kinematics(sk.parents, r, lpos)[1][:, 5, [0, 2]]  # noqa: E731  (T, 2) left ankle
    before = ankle(lrot)
    assert np.linalg.norm(before[24] - before[15]) > 4.0  # it slides
    for lo, hi, pin in ((15, 40, 14), (0, 20, 20)):  # fixed before the cleaned frames, or after them
        out, pos = clean_foot_contacts_within(sk, lrot, lpos, FPS, lo, hi)
        assert np.array_equal(out[:lo], lrot[:lo]) and np.array_equal(out[hi:], lrot[hi:]) and pos is not lpos
        p = ankle(out)
        span = range(max(lo, 12), min(hi, 28))
        assert max(np.linalg.norm(p[t] - before[pin]) for t in span) < 0.2, (lo, hi)
    out, _ = clean_foot_contacts_within(sk, lrot, lpos, FPS, 15, 25)  # fixed on both sides of the contact
    p = ankle(out)
    line = before[14] + (np.arange(15, 25) - 14)[:, None] / 11 * (before[25] - before[14])[None]
    assert np.abs(p[15:25] - line).max() < 0.2  # from one pin to the other at constant speed
    assert np.array_equal(clean_foot_contacts_within(sk, lrot, lpos, FPS, 7, 7)[0], lrot)
    with pytest.raises(ValueError, match="frames"):
        clean_foot_contacts_within(sk, lrot, lpos, FPS, 5, 41)
