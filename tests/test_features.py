"""Pose features: exact inverse, scaling, channel names, serialisation, invariances, conditioning."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dcmm.features import (DROP_RANGE, EULER_ORDERS, ORDER_TIE_DEG, ROOT_CHANNELS, FeatureSpec, SkeletonMismatchError,
                           decode_normalised, decode_raw, encode, encode_motion, encode_raw, fit_spec)
from dcmm.io.bvh import Motion, parse_bvh
from dcmm.kinematics import forward_kinematics, motion_to_local, quat_apply, quat_mul, resample_local, \
    rotation_angle_deg
from tests.synthetic import make_bvh_text

FPS = 10.0
ROT_TOL_DEG = 1e-3  # exact-inverse paths (rotation_angle_deg itself resolves ~2e-6 degrees)
PATH_TOL_CM = 0.5

# A skeleton unlike the shared data: 13 joints, rotation-only joints in ZYX order, a 6-channel root,
# and two hinges (joints rotating about one axis only: their other Euler channels never move).
SYN = dict(num_joints=13, channels=3, root_channels=6, orders="ZYX", seed=21, hinge={4: "X", 9: "Z"})
HINGES = {4: "X", 9: "Z"}


def syn_motion(k: int, frames: int = 120, **kw) -> Motion:
    return parse_bvh(make_bvh_text(frames=frames, motion_seed=k, **{**SYN, **kw}), f"syn_{k}.bvh")


def to_clips(motions):
    return [resample_local(*motion_to_local(m), m.fps, FPS) for m in motions]


@pytest.fixture(scope="module")
def syn():
    motions = [syn_motion(k) for k in range(8)]
    clips = to_clips(motions)
    spec = fit_spec(motions[0].skeleton, motions[0].values[0], clips, FPS)
    return motions, clips, spec


REAL_CLIPS = 40


@pytest.fixture(scope="module")
def real(real_motions):
    motions = real_motions(REAL_CLIPS)
    clips = to_clips(motions)
    spec = fit_spec(motions[0].skeleton, motions[0].values[0], clips, FPS)
    return motions, clips, spec


def root_path(spec, lrot, lpos):
    return forward_kinematics(spec.skeleton.parents, lrot, lpos)[1][:, spec.root]


def round_trip_errors(spec, clips, raw: bool):
    """Max rotation error (degrees, over every joint and frame) and root path error (file units)."""
    rot, path = 0.0, 0.0
    for lr, lp in clips:
        if raw:
            feats, start = encode_raw(spec, lr, lp)
            lr2, lp2 = decode_raw(spec, feats, start)
        else:
            feats, start = encode(spec, lr, lp)
            lr2, lp2 = decode_normalised(spec, feats, start)
        rot = max(rot, float(rotation_angle_deg(lr, lr2).max()))
        path = max(path, float(np.abs(root_path(spec, lr, lp) - root_path(spec, lr2, lp2)).max()))
    return rot, path


# ------------------------------------------------------------------ exact inverse

def test_spec_shape_on_synthetic(syn):
    motions, clips, spec = syn
    sk = motions[0].skeleton
    assert spec.root == 0 and spec.joints == list(range(1, 13))
    assert len(spec.keep) == 6 + 3 * 12
    dropped = [n for n, k in zip(spec.all_names, spec.keep) if not k]
    want = sorted(f"{sk.names[j]}.{a}" for j, h in HINGES.items() for a in "XYZ" if a != h)
    assert sorted(dropped) == want
    assert spec.dim == len(spec.keep) - 4


def test_raw_round_trip_synthetic(syn):
    motions, clips, spec = syn
    rot, path = round_trip_errors(spec, clips, raw=True)
    assert rot < ROT_TOL_DEG and path < PATH_TOL_CM
    # same performer: every joint's world position is reproduced, not just the root's
    for lr, lp in clips:
        feats, start = encode_raw(spec, lr, lp)
        lr2, lp2 = decode_raw(spec, feats, start)
        g1 = forward_kinematics(spec.skeleton.parents, lr, lp)[1]
        g2 = forward_kinematics(spec.skeleton.parents, lr2, lp2)[1]
        assert np.abs(g1 - g2).max() < 1e-6


def test_normal_round_trip_synthetic(syn):
    """Dropped hinge channels are exactly constant here, so the normal path is exact too."""
    motions, clips, spec = syn
    rot, path = round_trip_errors(spec, clips, raw=False)
    assert rot < ROT_TOL_DEG and path < PATH_TOL_CM


def test_raw_round_trip_below_a_rotated_static_root():
    """The moving root hangs below a static, rotated and shifted joint (like joint_Root)."""
    motions = [parse_bvh(make_bvh_text(8, frames=60, static_root=True, channels=[6, 6, 3, 3, 3, 3, 3, 3],
                                       orders="ZXY", turn_rate=0.0, seed=5, motion_seed=k)) for k in range(3)]
    for m in motions:
        m.values[:, :6] = [10.0, -3.0, 7.0, 20.0, 90.0, -35.0]  # static joint: off the origin, lying down
    clips = to_clips(motions)
    spec = fit_spec(motions[0].skeleton, motions[0].values[0], clips, FPS)
    assert spec.root == 1 and 0 not in spec.joints
    rot, path = round_trip_errors(spec, clips, raw=True)
    assert rot < ROT_TOL_DEG and path < PATH_TOL_CM
    root = [spec.root_values(encode_raw(spec, lr, lp)[0]) for lr, lp in clips]
    tilts = np.concatenate([np.stack([r["tilt_x"], r["tilt_z"]], axis=1) for r in root])
    assert np.degrees(np.abs(tilts)).max() < 30  # R_ref removed the 90-degree lie: tilts stay small


def test_raw_round_trip_real(real):
    motions, clips, spec = real
    rot, path = round_trip_errors(spec, clips, raw=True)
    assert rot < ROT_TOL_DEG, f"rotation error {rot} deg"
    assert path < PATH_TOL_CM, f"root path error {path} cm"


def _dropped_deviation_deg(spec, raw):
    """Per frame and feature joint: summed |value - fill| of its dropped channels, in degrees."""
    dev = np.abs(raw - spec.fill) * ~spec.keep
    per_joint = spec.joint_values(dev).sum(-1)  # (T, J')
    return np.degrees(per_joint)


def test_normal_round_trip_real_loses_only_dropped_channels(real):
    """Decoding from normalised features differs from the raw inverse only by the dropped channels:
    a joint's rotation error is at most the summed deviation of its dropped Euler angles from the
    constants that replace them (one Euler angle off by d moves the rotation by exactly d)."""
    motions, clips, spec = real
    assert spec.rotation == "euler"
    worst_free, worst = 0.0, 0.0
    for lr, lp in clips:
        x, start = encode(spec, lr, lp)
        lr2, lp2 = decode_normalised(spec, x, start)
        err = rotation_angle_deg(lr, lr2)  # (T, J)
        bound = np.zeros_like(err)
        bound[:, spec.joints] = _dropped_deviation_deg(spec, encode_raw(spec, lr, lp)[0])
        assert np.all(err <= bound + ROT_TOL_DEG)
        free = bound < 1e-12  # joints with nothing dropped are reproduced exactly
        worst_free = max(worst_free, float(err[free].max()))
        worst = max(worst, float(err.max()))
        path = np.abs(root_path(spec, lr, lp) - root_path(spec, lr2, lp2)).max()
        assert path < PATH_TOL_CM
    assert worst_free < ROT_TOL_DEG
    assert worst < np.degrees(DROP_RANGE["euler"])  # a dropped channel moves less than this


@pytest.mark.xfail(strict=True, reason=(
    "the 1-degree drop threshold also drops real (if tiny) motion: LowerArm.Z (~0.07 deg) and, on "
    "some subsets, LowerLeg_R.X (~0.6 deg), so the normal path is off by up to ~0.6-0.8 deg, not "
    "conversion noise; strict so that it reports when DROP_RANGE or the fill changes"))
def test_normal_round_trip_real_within_005_degrees(real):
    motions, clips, spec = real
    rot, _ = round_trip_errors(spec, clips, raw=False)
    assert rot < 0.05


# ------------------------------------------------------------------ scaling and names

@pytest.mark.parametrize("which", ["syn", "real"])
def test_training_features_lie_in_unit_range(which, request):
    motions, clips, spec = request.getfixturevalue(which)
    x = np.concatenate([encode(spec, lr, lp)[0] for lr, lp in clips])
    assert x.shape[1] == spec.dim == len(spec.lo) == len(spec.hi)
    assert x.min() >= -1 - 1e-9 and x.max() <= 1 + 1e-9
    np.testing.assert_allclose(x.min(0), -1, atol=1e-9)  # min/max of the training split: both reached
    np.testing.assert_allclose(x.max(0), 1, atol=1e-9)


def test_channels_by_name(syn):
    motions, clips, spec = syn
    names = spec.names
    assert len(names) == spec.dim and len(set(names)) == len(names)
    assert names[:6] == ["root.vel_x", "root.vel_z", "root.yaw_rate", "root.height", "root.tilt_x", "root.tilt_z"]
    assert spec.joint_channels("root") == list(range(6))
    sk = spec.skeleton
    for j, order in zip(spec.joints, spec.orders):
        idx = spec.joint_channels(sk.names[j])
        assert [names[i] for i in idx] == [f"{sk.names[j]}.{a}" for a in order
                                           if f"{sk.names[j]}.{a}" in names]
        for i in idx:
            assert spec.channel(names[i]) == i
    hinge = sk.names[4]
    assert [names[i] for i in spec.joint_channels(hinge)] == [f"{hinge}.X"]
    with pytest.raises(KeyError):
        spec.channel(f"{hinge}.Y")  # dropped
    with pytest.raises(KeyError):
        spec.joint_channels("NoSuchJoint")
    assert spec.joint_channels(sk.names[spec.root]) == list(range(6))  # the root joint names the root segment

    # the channels mean what their names say (the synthetic root walks at 40 units/s along its heading)
    lr, lp = clips[0]
    raw = spec.denormalise(encode(spec, lr, lp)[0])
    world = root_path(spec, lr, lp)
    np.testing.assert_allclose(raw[:, spec.channel("root.height")], world[:, 1], atol=1e-9)
    assert np.median(raw[:, spec.channel("root.vel_z")]) == pytest.approx(40.0 / FPS, rel=0.05)
    assert np.abs(np.median(raw[:, spec.channel("root.vel_x")])) < 0.1 * 40.0 / FPS
    j = 1
    want = Rotation.from_quat(lr[:, j]).as_euler(spec.orders[0])
    got = np.stack([raw[:, spec.channel(f"{sk.names[j]}.{a}")] for a in spec.orders[0]], axis=1)
    assert rotation_angle_deg(Rotation.from_euler(spec.orders[0], got).as_quat(),
                              Rotation.from_euler(spec.orders[0], want).as_quat()).max() < ROT_TOL_DEG


def test_channel_scale_units(syn):
    motions, clips, spec = syn
    scale = spec.channel_scale()
    i = spec.channel("root.height")
    assert scale[i] == pytest.approx(0.5 * (spec.hi[i] - spec.lo[i]))
    k = spec.channel(spec.names[6])  # a joint angle: degrees per unit
    assert scale[k] == pytest.approx(np.degrees(0.5 * (spec.hi[k] - spec.lo[k])))


@pytest.mark.parametrize("which", ["syn", "real"])
def test_spec_json_round_trip(which, request):
    motions, clips, spec = request.getfixturevalue(which)
    back = FeatureSpec.from_dict(json.loads(spec.to_json()))
    assert back.names == spec.names and back.orders == spec.orders and back.joints == spec.joints
    for lr, lp in clips[:5]:
        x, start = encode(spec, lr, lp)
        x2, start2 = encode(back, lr, lp)
        np.testing.assert_array_equal(x, x2)
        np.testing.assert_array_equal(start, start2)
        d1, d2 = decode_normalised(spec, x, start), decode_normalised(back, x, start)
        np.testing.assert_array_equal(d1[0], d2[0])
        np.testing.assert_array_equal(d1[1], d2[1])


# ------------------------------------------------------------------ invariance

def _turn_and_shift(spec, lr, lp, theta, shift):
    """The clip turned by ``theta`` about world Y and moved by ``shift`` (horizontal)."""
    prot, ppos = spec.parent_world
    inv = prot * np.array([-1, -1, -1, 1.0])
    q = Rotation.from_euler("y", theta).as_quat()
    r = spec.root
    grot = quat_mul(prot, lr[:, r])
    gpos = ppos + quat_apply(prot, lp[:, r])
    lr2, lp2 = lr.copy(), lp.copy()
    lr2[:, r] = quat_mul(inv, quat_mul(q, grot))
    lp2[:, r] = quat_apply(inv, quat_apply(q, gpos) + shift - ppos)
    return lr2, lp2


@pytest.mark.parametrize("which", ["syn", "real"])
def test_heading_invariance(which, request):
    motions, clips, spec = request.getfixturevalue(which)
    theta, shift = np.radians(137.0), np.array([250.0, 0.0, -90.0])
    for lr, lp in clips[:6]:
        x, start = encode(spec, lr, lp)
        lr2, lp2 = _turn_and_shift(spec, lr, lp, theta, shift)
        x2, start2 = encode(spec, lr2, lp2)
        np.testing.assert_allclose(x2, x, atol=1e-7)  # every feature channel is unchanged
        # only the start state moves: position turned and shifted, heading turned
        c, s = np.cos(theta), np.sin(theta)
        np.testing.assert_allclose(start2[:2], [c * start[0] + s * start[1] + shift[0],
                                                -s * start[0] + c * start[1] + shift[2]], atol=1e-9)
        assert np.cos(start2[2] - start[2] - theta) == pytest.approx(1.0, abs=1e-12)
        # and decoding the unchanged features from the new start gives the turned clip
        lr3, lp3 = decode_normalised(spec, x, start2)
        np.testing.assert_allclose(root_path(spec, lr3, lp3), root_path(spec, lr2, lp2), atol=1e-6)


# ------------------------------------------------------------------ conditioning (real data)

def _middle_p999(quats, order):
    return float(np.percentile(np.abs(np.degrees(Rotation.from_quat(quats).as_euler(order)[:, 1])), 99.9))


def test_euler_orders_are_well_conditioned_on_real_data(real):
    motions, clips, spec = real
    sk = spec.skeleton
    spine = sk.index("Spine")
    q = np.concatenate([lr[:, spine] for lr, _ in clips])
    order = spec.orders[spec.joints.index(spine)]
    assert _middle_p999(q, "ZXY") > 60  # the file's own order sits near gimbal lock (~90 degrees)
    assert order != "ZXY" and _middle_p999(q, order) < 20
    assert spec.diagnostics["joints"]["Spine"]["middle_p999_deg"] == pytest.approx(_middle_p999(q, order), abs=0.5)
    raw = np.concatenate([encode_raw(spec, lr, lp)[0] for lr, lp in clips])
    lo, hi = np.percentile(raw[:, spec.joint_slice], [0.1, 99.9], axis=0)
    assert np.degrees(hi - lo).max() < 360
    for j, order in zip(spec.joints, spec.orders):
        qj = np.concatenate([lr[:, j] for lr, _ in clips])
        scores = {o: _middle_p999(qj, o) for o in EULER_ORDERS}
        assert scores[order] <= min(scores.values()) + ORDER_TIE_DEG + 1e-9, sk.names[j]  # the best order
        # no joint near gimbal lock; the upper arms' best order reaches ~62 degrees, all others < 25
        assert scores[order] < 75, sk.names[j]
    for name, ch in spec.diagnostics["channels"].items():
        if not name.startswith("root.") and ch["after"] is not None:
            assert ch["after"][1] - ch["after"][0] < 360, name


def test_gimbal_prone_synthetic_joint_gets_another_order():
    """A ZYX joint whose middle (Y) angle hovers around 85 degrees is re-ordered."""
    motions = [syn_motion(k, frames=90) for k in range(4)]
    col = motions[0].skeleton.channel_offsets()[2] + 1  # joint 2's Yrotation (ZYX: Z, Y, X)
    for m in motions:
        m.values[:, col] = 85.0 + 4.0 * np.sin(np.arange(m.num_frames) / 7.0)
    clips = to_clips(motions)
    spec = fit_spec(motions[0].skeleton, motions[0].values[0], clips, FPS)
    k = spec.joints.index(2)
    assert spec.diagnostics["joints"][motions[0].skeleton.names[2]]["file_order"] == "ZYX"
    assert spec.orders[k] != "ZYX"
    q = np.concatenate([lr[:, 2] for lr, _ in clips])
    assert _middle_p999(q, "ZYX") > 80 and _middle_p999(q, spec.orders[k]) < 45
    rot, _ = round_trip_errors(spec, clips, raw=False)
    assert rot < ROT_TOL_DEG


# ------------------------------------------------------------------ 6d, skeleton checks, motions

@pytest.mark.parametrize("which", ["syn", "real"])
def test_rot6d_round_trip(which, request):
    motions, clips, _ = request.getfixturevalue(which)
    spec = fit_spec(motions[0].skeleton, motions[0].values[0], clips, FPS, rotation="6d")
    assert spec.rotation == "6d" and len(spec.keep) == 6 + 6 * len(spec.joints)
    assert spec.all_names[6:12] == [f"{spec.skeleton.names[spec.joints[0]]}.r{c}" for c in
                                    ("00", "10", "20", "01", "11", "21")]
    rot, path = round_trip_errors(spec, clips, raw=True)
    assert rot < ROT_TOL_DEG and path < PATH_TOL_CM
    if which == "syn":  # hinges: the dropped 6d entries are exactly constant
        rot, path = round_trip_errors(spec, clips, raw=False)
        assert rot < ROT_TOL_DEG and path < PATH_TOL_CM
    x = np.concatenate([encode(spec, lr, lp)[0] for lr, lp in clips])
    assert x.min() >= -1 - 1e-9 and x.max() <= 1 + 1e-9
    back = FeatureSpec.from_dict(json.loads(spec.to_json()))
    np.testing.assert_array_equal(encode(back, *clips[0])[0], encode(spec, *clips[0])[0])


def test_bad_rotation_kind(syn):
    motions, clips, _ = syn
    with pytest.raises(ValueError, match="rotation"):
        fit_spec(motions[0].skeleton, motions[0].values[0], clips, FPS, rotation="quat")


def test_skeleton_mismatch(syn):
    motions, clips, spec = syn
    spec.check_skeleton(motions[3].skeleton)  # same layout: fine
    other_offsets = syn_motion(0)
    other_offsets.skeleton.offsets = other_offsets.skeleton.offsets * 1.1
    spec.check_skeleton(other_offsets.skeleton)  # another performer (bone lengths) is fine
    others = [
        parse_bvh(make_bvh_text(12, channels=3, orders="ZYX", seed=21)),  # another joint count
        parse_bvh(make_bvh_text(13, channels=3, orders="ZXY", seed=21)),  # another channel order
        parse_bvh(make_bvh_text(13, channels=3, orders="ZYX", seed=22)),  # another tree
    ]
    renamed = syn_motion(0)
    renamed.skeleton.names = [n.replace("J1", "K1") for n in renamed.skeleton.names]
    for m in others + [renamed]:
        assert m.skeleton.layout_signature() != spec.skeleton.layout_signature()
        with pytest.raises(SkeletonMismatchError, match="different skeleton"):
            spec.check_skeleton(m.skeleton)
        with pytest.raises(SkeletonMismatchError):
            encode_motion(spec, m)


def test_encode_motion_and_clip_to_motion(syn):
    motions, clips, spec = syn
    m = motions[2]
    x, start = encode_motion(spec, m)  # 30 fps file, features at 10 fps
    x2, start2 = encode(spec, *clips[2])
    np.testing.assert_array_equal(x, x2)
    from dcmm.generate import clip_to_motion

    out = clip_to_motion(spec, x, start=start, source="gen.bvh")
    assert out.fps == pytest.approx(FPS) and out.source == "gen.bvh"
    assert out.values.shape == (len(x), m.skeleton.num_channels)
    lr, lp = motion_to_local(out)
    assert rotation_angle_deg(lr, clips[2][0]).max() < ROT_TOL_DEG


@pytest.mark.parametrize("rotation", ["euler", "6d"])
def test_position_decoder_matches_numpy_fk_for_both_rotation_kinds(syn, rotation):
    import torch

    from dcmm.positions import clip_positions
    from dcmm.features_torch import PositionDecoder

    motions, clips, _ = syn
    spec = fit_spec(motions[0].skeleton, motions[0].values[0], clips, FPS, rotation=rotation)
    x = encode(spec, *clips[0])[0][:30]
    pos = PositionDecoder(spec)(torch.tensor(x[None], dtype=torch.float32))[0].numpy()
    np.testing.assert_allclose(pos, clip_positions(spec, x), atol=1e-2)  # cm; float32 against float64
    some = PositionDecoder(spec)(torch.tensor(x[None], dtype=torch.float32), frames=[0, 29], joints=[2, 1])[0].numpy()
    np.testing.assert_allclose(some, pos[[0, 29]][:, [2, 1]], atol=1e-4)


@pytest.mark.parametrize("rotation", ["euler", "6d"])
def test_named_segments_cover_the_raw_vector_in_order(syn, rotation):
    motions, clips, _ = syn
    spec = fit_spec(motions[0].skeleton, motions[0].values[0], clips, FPS, rotation=rotation)
    names = np.array(spec.all_names)
    assert spec.all_dim == len(names) == len(spec.keep)
    assert list(names[spec.root_slice]) == [f"root.{c}" for c in ROOT_CHANNELS]
    assert spec.root_slice.stop == spec.joint_slice.start and spec.joint_slice.stop == len(names)
    per_joint = spec.joint_values(names[None])[0]  # (J', joint_width) names, one row per feature joint
    assert per_joint.shape == (len(spec.joints), spec.joint_width)
    for j, row in zip(spec.joints, per_joint):
        assert all(n.startswith(spec.skeleton.names[j] + ".") for n in row)
    raw, _ = encode_raw(spec, *clips[0])
    root = spec.root_values(raw)
    assert list(root) == list(ROOT_CHANNELS)
    assert np.array_equal(root["height"], raw[:, list(names).index("root.height")])


def test_torch_twins_of_root_integration_and_gram_schmidt_match_numpy_in_float64():
    """features_torch restates the root integration, the Euler matrices and the 6-D Gram-Schmidt for
    autograd; on random inputs in float64 they give the numpy (scipy) results."""
    import torch

    from dcmm import features, features_torch

    rng = np.random.default_rng(11)
    scale = {"vel_x": 4.0, "vel_z": 4.0, "yaw_rate": 0.4, "height": 90.0, "tilt_x": 0.3, "tilt_z": 0.3}
    root = {c: rng.normal(size=(3, 60)) * scale[c] for c in ROOT_CHANNELS}  # (B, T) each
    yaw_t, pos_t = features_torch.integrate_root({c: torch.from_numpy(v) for c, v in root.items()})
    for b in range(3):
        yaw, pos = features.integrate_root({c: v[b] for c, v in root.items()})
        np.testing.assert_allclose(yaw_t[b].numpy(), yaw, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pos_t[b].numpy(), pos, rtol=0, atol=1e-10)
    assert np.abs(pos).max() > 10  # the path went somewhere: a sign error in R_y would show
    angles = rng.uniform(-np.pi, np.pi, (50, 3))
    for order in EULER_ORDERS:
        m = features_torch.euler_matrix(order, torch.from_numpy(angles)).numpy()
        np.testing.assert_allclose(m, Rotation.from_euler(order, angles).as_matrix(), rtol=0, atol=1e-12)
    r6 = rng.normal(size=(4, 5, 6))  # neither unit nor orthogonal columns
    np.testing.assert_allclose(features_torch.rot6d_matrix(torch.from_numpy(r6)).numpy(),
                               features.rot6d_matrix(r6), rtol=0, atol=1e-12)


# ------------------------------------------------------------------ partial keys and layouts

def test_joint_mask_selects_exactly_the_named_joints(syn):
    from dcmm.errors import InputError
    motions, clips, spec = syn
    sk = spec.skeleton
    a, b = sk.names[spec.joints[0]], sk.names[spec.joints[3]]
    mask = spec.joint_mask([a, "root"])
    want = np.zeros(spec.dim)
    want[spec.joint_channels(a) + spec.joint_channels("root")] = 1.0
    np.testing.assert_array_equal(mask, want)
    assert set(np.unique(mask)) == {0.0, 1.0} and mask.shape == (spec.dim,)
    assert spec.joint_mask([b]).sum() == len(spec.joint_channels(b))
    with pytest.raises(InputError, match="^no joint 'Nope'"):  # the KeyError's quotes are stripped
        spec.joint_mask(["Nope"])
    dropped = _dropping(spec, a)
    with pytest.raises(InputError, match="have no channels the model uses"):
        dropped.joint_mask([a])
    np.testing.assert_array_equal(dropped.joint_mask([a, b]), dropped.joint_mask([b]))


def _dropping(spec, joint):
    """``spec`` with every channel of ``joint`` dropped (as if it never moved in the data)."""
    d = json.loads(spec.to_json())
    keep = np.array(spec.keep)
    gone = [i for i, n in enumerate(spec.all_names) if n.startswith(f"{joint}.")]
    kept_gone = [spec.names.index(spec.all_names[i]) for i in gone if keep[i]]
    keep[gone] = False
    d.update(keep=keep.astype(int).tolist(), lo=np.delete(spec.lo, kept_gone).tolist(),
             hi=np.delete(spec.hi, kept_gone).tolist())
    return FeatureSpec.from_dict(d)


def test_joint_channels_of_a_joint_without_used_channels_is_empty(syn):
    motions, clips, spec = syn
    name = spec.skeleton.names[spec.joints[1]]
    assert spec.joint_channels(name) != [] and _dropping(spec, name).joint_channels(name) == []
    with pytest.raises(KeyError, match="no joint 'Nope'"):
        spec.joint_channels("Nope")


def _with(spec, **changes):
    d = json.loads(spec.to_json())
    d.update(changes)
    return FeatureSpec.from_dict(d)


def test_same_layout_and_check_layout_compare_every_part(syn):
    motions, clips, spec = syn
    same = FeatureSpec.from_dict(json.loads(spec.to_json()))
    assert spec.same_layout(same)
    spec.check_layout(same)
    lo, hi = np.array(spec.lo), np.array(spec.hi)
    lo[2] -= 0.5
    hi[5] += 0.5
    keep = np.array(spec.keep)
    keep[np.flatnonzero(keep)[-1]] = False
    changed = {"lo": _with(spec, lo=lo.tolist()), "hi": _with(spec, hi=hi.tolist()),
               "names": _with(spec, keep=keep.astype(int).tolist(), lo=spec.lo[:-1].tolist(),
                              hi=spec.hi[:-1].tolist())}
    for what, other in changed.items():
        assert not spec.same_layout(other), what
        assert not other.same_layout(spec), what
        with pytest.raises(SkeletonMismatchError, match=f"^{what}: same skeleton, but its feature channels"):
            spec.check_layout(other, what)
    other_skeleton = fit_spec(parse_bvh(make_bvh_text(12, channels=3, orders="ZYX", seed=21)).skeleton,
                              *_first_values_and_clips(12))
    assert not spec.same_layout(other_skeleton)
    with pytest.raises(SkeletonMismatchError, match="^dataset has a different skeleton"):
        spec.check_layout(other_skeleton)


def _first_values_and_clips(num_joints):
    ms = [parse_bvh(make_bvh_text(num_joints, channels=3, orders="ZYX", seed=21, motion_seed=k, frames=60))
          for k in range(2)]
    return ms[0].values[0], to_clips(ms), FPS


def test_spec_dict_keeps_types_and_every_field(syn):
    motions, clips, spec = syn
    d = json.loads(spec.to_json())
    assert d["keep"] == spec.keep.astype(int).tolist() and all(type(v) is int for v in d["keep"])
    assert d["names"] == spec.names and d["diagnostics"] == json.loads(json.dumps(spec.diagnostics))
    assert d["diagnostics"], "fit_spec records channel ranges"
    back = FeatureSpec.from_dict(d)
    assert isinstance(back.fps, float) and back.fps == spec.fps
    assert back.diagnostics == d["diagnostics"]
    for k in ("reference_values", "root_ref", "branch_centers", "fill", "lo", "hi"):
        assert getattr(back, k).dtype == np.float64, k
    d["fps"] = 10  # an integer in the JSON still gives a float rate
    d["lo"] = [int(v) for v in np.floor(spec.lo)]
    back = FeatureSpec.from_dict(d)
    assert isinstance(back.fps, float) and back.lo.dtype == np.float64
    del d["diagnostics"]
    assert FeatureSpec.from_dict(d).diagnostics == {}


# ------------------------------------------------------------------ helpers of the fit

def test_rot6d_to_quat_orthonormalises_like_gram_schmidt():
    """Stored columns of any length, the second leaning on the first, give the rotation they span."""
    from dcmm.features import _rot6d_to_quat
    R = Rotation.random(8, random_state=5).as_matrix()  # (8, 3, 3)
    a = R[:, :, 0] * np.linspace(0.2, 3.0, 8)[:, None]
    b = 0.5 * R[:, :, 1] + 2.0 * R[:, :, 0]
    q = _rot6d_to_quat(np.concatenate([a, b], axis=-1).reshape(2, 4, 6))
    assert q.shape == (2, 4, 4)
    assert rotation_angle_deg(q.reshape(8, 4), Rotation.from_matrix(R).as_quat()).max() < 1e-6


def _static_root_skeleton_and_clips(move: float, frames: int = 5):
    m = parse_bvh(make_bvh_text(5, frames=frames, static_root=True, channels=6, seed=3))
    lrot, lpos = motion_to_local(m)
    lpos = lpos.copy()
    lpos[:, 0] = 0.0  # joint 0: position channels that never move
    lpos[:, 1] = 0.0
    lpos[:, 1, 0] = move * (np.arange(frames) % 2)  # joint 1 moves by `move` along x
    for j in range(2, 5):
        lpos[:, j] = lpos[0, j]
    return m.skeleton, [(lrot[:0], lpos[:0]), (lrot, lpos)]  # an empty clip first: it is skipped


def test_find_moving_root_takes_the_first_joint_that_moves():
    from dcmm.features import find_moving_root
    sk, clips = _static_root_skeleton_and_clips(0.5)
    assert find_moving_root(sk, clips) == 1
    sk, clips = _static_root_skeleton_and_clips(1e-6)  # moving by 1e-6 is not moving
    assert find_moving_root(sk, clips) == 0  # no joint moves: the first root


def test_descendants_stay_below_their_root():
    from dcmm.features import _descendants
    parents = np.array([-1, 0, 1, -1, 3, 3, 1])
    assert _descendants(parents, 0) == [1, 2, 6]
    assert _descendants(parents, 3) == [4, 5]
    assert _descendants(parents, 1) == [2, 6]


def test_choose_order_keeps_the_file_order_within_the_tie_margin():
    from dcmm.features import _choose_order
    # rotations about Y only: orders with Y in the middle score the largest |Y| angle, others 0
    small = Rotation.from_euler("Y", np.linspace(-0.5, 0.5, 50)[:, None] * ORDER_TIE_DEG, degrees=True).as_quat()
    order, score = _choose_order(small, "XYZ")
    assert order == "XYZ" and score == pytest.approx(0.5 * ORDER_TIE_DEG, rel=1e-3)  # within the margin
    large = Rotation.from_euler("Y", np.linspace(-40, 40, 50)[:, None], degrees=True).as_quat()
    order, score = _choose_order(large, "XYZ")
    assert order[1] != "Y" and score < 1e-6  # 40 degrees worse: another order
    assert _choose_order(large, "")[0] == order  # a joint without a file order gets the best one


def test_diagnostics_compare_each_euler_channel_with_the_file_order(syn):
    motions, clips, spec = syn
    name = spec.all_names[6]  # the first joint channel, after the 6 root ones
    before = spec.diagnostics["channels"][name]["before"]
    assert before is not None and len(before) == 2 and before[0] < before[1]
    assert spec.diagnostics["channels"]["root.vel_x"]["before"] is None


def test_root_segment_without_used_channels_is_empty_not_an_error(syn):
    motions, clips, spec = syn
    assert _dropping(spec, "root").joint_channels("root") == []


def test_fit_records_orders_branch_centres_and_ranges(syn):
    """Every fitted quantity is what its definition says, recomputed here from the clips."""
    motions, clips, spec = syn
    sk = spec.skeleton
    for j, o in zip(spec.joints, spec.orders):
        d = spec.diagnostics["joints"][sk.names[j]]
        assert d["file_order"] == sk.rotation_order(j) and d["order"] == o and d["middle_p999_deg"] >= 0
    # branch centre = circular mean of each fitted Euler channel over every frame
    ang = np.stack([Rotation.from_quat(np.concatenate([lr[:, j] for lr, _ in clips])).as_euler(o)
                    for j, o in zip(spec.joints, spec.orders)], axis=1)  # (N, J', 3)
    want = np.arctan2(np.sin(ang).mean(0), np.cos(ang).mean(0)).reshape(-1)
    np.testing.assert_allclose(spec.branch_centers, want, atol=1e-9)
    # the "after" range of each channel is its 0.1-99.9 percentile range in the features
    raw = np.concatenate([encode_raw(spec, lr, lp)[0] for lr, lp in clips])
    for i, name in enumerate(spec.all_names[:8]):
        conv = np.degrees if spec.is_angle(name) else float
        want = [float(conv(np.percentile(raw[:, i], 0.1))), float(conv(np.percentile(raw[:, i], 99.9)))]
        np.testing.assert_allclose(spec.diagnostics["channels"][name]["after"], want, rtol=1e-9, atol=1e-9)


def test_fit_does_not_depend_on_the_seed_when_every_frame_is_used(syn):
    """Below ``max_fit_frames`` the fit sees every frame exactly once, whatever the seed."""
    motions, clips, spec = syn
    other = fit_spec(motions[0].skeleton, motions[0].values[0], clips, FPS, seed=7)
    assert other.orders == spec.orders
    np.testing.assert_allclose(other.branch_centers, spec.branch_centers, rtol=0, atol=1e-12)  # summation order only


def test_6d_fit_keeps_the_file_orders_and_has_no_branch_centres(syn):
    motions, clips, _ = syn
    spec = fit_spec(motions[0].skeleton, motions[0].values[0], clips, FPS, rotation="6d")
    sk = spec.skeleton
    assert spec.orders == [sk.rotation_order(j) for j in spec.joints]
    np.testing.assert_array_equal(spec.branch_centers, np.zeros(3 * len(spec.joints)))


def test_parent_world_is_the_forward_kinematics_of_the_reference_frame():
    """The moving root's static parent chain, posed by the reference frame (here: not the identity)."""
    from dcmm.features import _parent_world
    m = parse_bvh(make_bvh_text(6, static_root=True, channels=6, seed=6))
    ref = m.values[0].copy()
    ref[:6] = [12.0, -3.0, 40.0, 30.0, -20.0, 50.0]  # joint 0 (the static root): position, then ZXY angles
    ref[6:9] = [1.0, 2.0, 3.0]  # joint 1's own position does not belong to its parent chain
    lrot, lpos = motion_to_local(Motion(m.skeleton, 1 / 30, ref[None]))
    grot, gpos = forward_kinematics(m.skeleton.parents, lrot, lpos)
    root = 1
    prot, ppos = _parent_world(m.skeleton, ref, root)
    assert rotation_angle_deg(prot, grot[0, 0]) < 1e-9
    np.testing.assert_allclose(ppos, gpos[0, 0], atol=1e-12)
    np.testing.assert_allclose(quat_apply(prot, lpos[0, 1]) + ppos, gpos[0, 1], atol=1e-9)
    deeper = _parent_world(m.skeleton, ref, 2)  # a root two levels down: the chain 0 -> 1
    assert rotation_angle_deg(deeper[0], grot[0, 1]) < 1e-9
    np.testing.assert_allclose(deeper[1], gpos[0, 1], atol=1e-9)


def test_float32_features_are_scaled_in_float64(syn):
    """Generator output is float32; scaling it back must not round in float32."""
    motions, clips, spec = syn
    x32 = np.random.default_rng(0).uniform(-1, 1, (4, spec.dim)).astype(np.float32)
    np.testing.assert_array_equal(spec.denormalise(x32), spec.denormalise(x32.astype(np.float64)))
    a, b = decode_normalised(spec, x32), decode_normalised(spec, x32.astype(np.float64))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_which_channels_are_angles(syn):
    motions, clips, spec = syn
    angles = {n for n in spec.all_names if spec.is_angle(n)}
    assert {"root.yaw_rate", "root.tilt_x", "root.tilt_z"} <= angles
    assert not angles & {"root.vel_x", "root.vel_z", "root.height"}
    assert all(spec.is_angle(n) for n in spec.all_names[spec.joint_slice])  # Euler joint channels
    six = _with(spec, rotation="6d")
    assert not six.is_angle("J1.r0") and six.is_angle("root.tilt_z")


def test_skeleton_mismatch_message_names_the_source_and_the_difference(syn):
    motions, clips, spec = syn
    renamed = syn_motion(0)
    renamed.skeleton.names = [n.replace("J1", "K1") for n in renamed.skeleton.names]
    renamed.source = "walk_07.bvh"
    mine, theirs = spec.skeleton.names, renamed.skeleton.names
    diff = sorted(set(mine) ^ set(theirs))
    assert len(diff) > 6
    with pytest.raises(SkeletonMismatchError) as e:
        encode_motion(spec, renamed)
    assert str(e.value) == (f"walk_07.bvh has a different skeleton from the model (joints differ: {diff[:6]}); "
                            f"the model expects {len(mine)} joints {mine[:4]}...; retarget the motion or use a "
                            "model trained on this skeleton")
    reordered = parse_bvh(make_bvh_text(13, channels=3, orders="ZXY", seed=21))
    with pytest.raises(SkeletonMismatchError, match=r"^motion has a different skeleton from the model \(same "
                                                    r"joints, different parents or channels\)"):
        spec.check_skeleton(reordered.skeleton)


def test_one_frame_clip_has_zero_root_velocities(syn):
    motions, clips, spec = syn
    lr, lp = clips[0]
    raw, start = encode_raw(spec, lr[:1], lp[:1])
    assert raw.shape == (1, len(spec.all_names))
    np.testing.assert_array_equal(raw[0, :3], [0.0, 0.0, 0.0])  # vel_x, vel_z, yaw_rate
    np.testing.assert_allclose(raw[0, 3:], encode_raw(spec, lr[:3], lp[:3])[0][0, 3:], atol=1e-12)  # the pose


def test_a_constant_root_channel_gets_a_tiny_positive_range(syn):
    """The root segment is always kept; a channel that never moves (height here) still scales finitely."""
    motions, clips, _ = syn
    flat = []
    for lr, lp in clips:
        lp = lp.copy()
        lp[:, 0, 1] = 90.0  # the root (joint 0, no parent chain) at a constant height
        flat.append((lr, lp))
    spec = fit_spec(motions[0].skeleton, motions[0].values[0], flat, FPS)
    i = spec.channel("root.height")
    assert spec.lo[i] == pytest.approx(90.0) and spec.hi[i] - spec.lo[i] == pytest.approx(1e-9, rel=1e-3)
    others = [k for k in range(spec.dim) if k != i]
    raw = np.concatenate([encode_raw(spec, lr, lp)[0][:, spec.keep] for lr, lp in flat])
    np.testing.assert_array_equal(spec.hi[others], raw[:, others].max(0))
    np.testing.assert_array_equal(spec.lo, raw.min(0))
    x = encode(spec, *flat[0])[0]
    assert np.isfinite(x).all() and np.all(x[:, i] == -1.0)


def test_fitted_orders_are_the_choice_over_every_frame(syn):
    from dcmm.features import _choose_order
    motions, clips, spec = syn
    sk = spec.skeleton
    for j, o in zip(spec.joints, spec.orders):
        q = np.concatenate([lr[:, j] for lr, _ in clips])
        assert o == _choose_order(q, sk.rotation_order(j))[0]
    assert spec.orders != [_choose_order(np.concatenate([lr[:, j] for lr, _ in clips]), "")[0]
                           for j in spec.joints], "the file's own order wins some ties on this skeleton"
