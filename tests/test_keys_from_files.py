"""A key taken from a BVH frame holds that frame's rotations: checked against the file's own channels
with scipy and an engine-style decoder (tests/test_export.py), not through dcmm's decoding."""
import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from dcmm.search import key_from_motion
from dcmm.io.bvh import write_bvh
from tests.test_export import bvh_rotations, engine_decode
from tests.tinydata import tiny_dataset, walking_motion


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("keys")).spec


def _joint_error_deg(spec, pose, path, frame) -> float:
    meta = {"channels": spec.names, "all_channels": spec.all_names, "spec": spec.to_dict()}
    rots, _ = engine_decode(meta, pose[None])
    want, _ = bvh_rotations(path)
    joints = [j for j in range(len(want)) if j != spec.root]  # the root's heading is stored as a rate
    return max(float(np.degrees((rots[j][0].inv() * want[j][frame]).magnitude())) for j in joints)


@pytest.mark.parametrize("fps", [10.0, 30.0, 60.0])
def test_key_pose_is_the_files_frame(spec, tmp_path, fps):
    motion = walking_motion(99, frames=int(4 * fps), fps=fps)  # a take the dataset never saw
    path = tmp_path / "take.bvh"
    write_bvh(path, motion)
    from dcmm.io.bvh import read_bvh

    motion = read_bvh(path)
    step = int(fps // spec.fps)
    for frame in (0, 7 * step, 7 * step + step - 1, motion.num_frames - 1):
        key = key_from_motion(spec, motion, frame)
        assert _joint_error_deg(spec, key.pose, path, frame) < 1e-3, frame
        # the next frame is another pose: a key taken one frame late would fail above
        if frame + 1 < motion.num_frames:
            assert _joint_error_deg(spec, key.pose, path, frame + 1) > 0.05


def test_key_tilt_and_height_are_the_files(spec, tmp_path):
    motion = walking_motion(5, frames=40, fps=10.0)
    path = tmp_path / "t.bvh"
    write_bvh(path, motion)
    key = key_from_motion(spec, motion, 12)
    raw = spec.denormalise(key.pose)
    height = raw[spec.channel("root.height")]
    _, root_pos = bvh_rotations(path, spec.root)
    assert height == pytest.approx(root_pos[12, 1], abs=1e-6)
    yaw_rate = raw[spec.channel("root.yaw_rate")] if "root.yaw_rate" in spec.names else None
    if yaw_rate is not None:  # heading change to the next frame, from the file's root rotations
        want, _ = bvh_rotations(path, spec.root)
        yaw = [R.from_quat(want[spec.root][f].as_quat()).as_euler("YXZ")[0] for f in (12, 13)]
        assert yaw_rate == pytest.approx(np.angle(np.exp(1j * (yaw[1] - yaw[0]))), abs=1e-4)


def test_key_fields_mask_timing_and_labels(spec):
    from dcmm.errors import InputError
    from dcmm.features import SkeletonMismatchError, encode
    from dcmm.kinematics import motion_to_local, resample_local
    motion = walking_motion(7, frames=30, fps=30.0)
    motion.source = "walk.bvh"
    lrot, lpos = motion_to_local(motion)
    joint = spec.skeleton.names[spec.joints[0]]
    key = key_from_motion(spec, motion, 13, joints=[joint], target_frame=4)
    np.testing.assert_array_equal(key.mask, spec.joint_mask([joint]))
    assert key.frame == 4 and key.joints == [joint]
    assert key.label == key.group == "walk.bvh:13"
    named = key_from_motion(spec, motion, 13, label="walk (clip c1):13")  # how the server names its keys
    assert named.label == "walk (clip c1):13" and named.group == "walk.bvh:13"  # the group stays the source frame
    np.testing.assert_array_equal(key.local_rot, lrot[13])
    np.testing.assert_array_equal(key.local_pos, lpos[13])
    whole = key_from_motion(spec, motion, 13)
    assert whole.mask is None and whole.joints is None and whole.frame is None
    np.testing.assert_array_equal(whole.pose, key.pose)
    with pytest.raises(InputError, match=r"^walk.bvh: frame 30 is outside 0..29$"):
        key_from_motion(spec, motion, 30)
    with pytest.raises(InputError, match="outside 0..29"):
        key_from_motion(spec, motion, -1)
    other = walking_motion(7, frames=30, fps=30.0)
    other.skeleton.names = [n + "_x" for n in other.skeleton.names]
    other.source = "other.bvh"
    with pytest.raises(SkeletonMismatchError, match="^other.bvh has a different skeleton"):
        key_from_motion(spec, other, 0)
    # a rate that is no multiple of the model's: the nearest resampled frame, the last one at the end
    m24 = walking_motion(8, frames=48, fps=24.0)
    lr, lp = resample_local(*motion_to_local(m24), m24.fps, spec.fps)
    x, _ = encode(spec, lr, lp)
    for frame in (0, 5, 17, 47):
        want = x[min(int(round(frame * spec.fps / m24.fps)), len(x) - 1)]
        np.testing.assert_array_equal(key_from_motion(spec, m24, frame).pose, want)
    assert not np.array_equal(key_from_motion(spec, m24, 17).pose, key_from_motion(spec, m24, 5).pose)


@pytest.mark.parametrize("scale", [0.01, 1.2])
def test_a_key_from_a_rig_of_another_size_stands_at_the_models_height(spec, scale):
    """A take in metres (x0.01) or of a taller performer (x1.2): the same joint rotations, so the same key,
    its root height at the model's size (before, the hips stood at 0.9 cm, the feet under the floor)."""
    from dcmm.search.keys import skeleton_scale

    motion = walking_motion(99, frames=40, fps=10.0)
    other = copy.deepcopy(motion)
    other.skeleton.offsets = other.skeleton.offsets * scale
    pos = [c for c, name in enumerate(_channel_names(other)) if name.endswith("position")]
    other.values[:, pos] *= scale
    assert skeleton_scale(spec, other.skeleton) == pytest.approx(skeleton_scale(spec, motion.skeleton) / scale)
    a, b = key_from_motion(spec, motion, 12), key_from_motion(spec, other, 12)
    np.testing.assert_allclose(b.pose, a.pose, atol=1e-6)
    np.testing.assert_allclose(b.local_pos[spec.root], a.local_pos[spec.root], rtol=1e-9)


def _channel_names(motion) -> list[str]:
    return [c for chans in motion.skeleton.channels for c in chans]


def test_a_key_from_the_same_rig_in_another_channel_layout_is_the_same_key(spec):
    """The rig with position channels on every joint (the shared data's layout; or Blender's export, three
    channels a joint, or --rotations-only): the same joints and parents, other channels. It was refused as
    "a different skeleton", and is the same key."""
    from dcmm.io.bvh import Motion, Skeleton

    motion = walking_motion(99, frames=40, fps=10.0)
    sk = motion.skeleton
    six = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    cols = []
    for j, chans in enumerate(sk.channels):
        j_values = motion.joint_channels(j)
        cols.append(j_values if len(chans) == 6 else np.hstack([np.broadcast_to(sk.offsets[j], (40, 3)), j_values]))
    assert all(c[:3] == ("Zrotation", "Xrotation", "Yrotation") for c in sk.channels[1:])
    other = Motion(Skeleton(list(sk.names), sk.parents.copy(), sk.offsets.copy(), [six] * sk.num_joints,
                            list(sk.end_sites)), motion.frame_time, np.hstack(cols), "six.bvh")
    assert other.skeleton.layout_signature() != spec.skeleton.layout_signature()
    a, b = key_from_motion(spec, motion, 12), key_from_motion(spec, other, 12)
    np.testing.assert_allclose(b.pose, a.pose, atol=1e-9)
    other.skeleton.names[1] = "Elsewhere"
    with pytest.raises(ValueError, match="different skeleton"):
        key_from_motion(spec, other, 12)
