"""The key-pose benchmark's own measuring code (benchmarks/keypose.py): the retrieval baseline with
keys in order, realism against other test files, and edited keys."""
import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmarks.keypose import HeldOutRealism, edited_keys, ordered_retrieval
from dcmm.search import channel_weights
from dcmm.features import decode_normalised, encode
from dcmm.retrieval import Retrieval
from tests.tinydata import tiny_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("kpb"))


def _brute_force(ds, poses):
    """The best (objective, window, frames) over every train window and every increasing frame triple."""
    best = (np.inf, None, None)
    T = ds.config.window
    for w, x in zip(ds.window_indices("train"), ds.windows(ds.window_indices("train"))):
        d = np.linalg.norm(x[:, None] - poses[None], axis=-1)  # (T, K)
        for frames in itertools.combinations(range(T), len(poses)):
            err = sum(d[f, k] for k, f in enumerate(frames))
            if err < best[0] - 1e-9:
                best = (err, int(w), list(frames))
    return best


def test_ordered_retrieval_is_exact_and_in_order(ds):
    R = Retrieval(ds, channel_weights(ds.spec, "normalised"), chunk=7)  # chunks smaller than the data
    test = ds.windows(ds.window_indices("test")[:2])
    poses = np.stack([test[0][20], test[1][3], test[0][8]]).astype(np.float64)  # out of any recorded order
    w, err, frames, _ = ordered_retrieval(R, poses)
    want = _brute_force(ds, poses)
    assert np.all(np.diff(frames) > 0)
    assert err == pytest.approx(want[0], rel=1e-4) and (w, frames) == (want[1], want[2])
    any_order = R.search(poses)
    assert any_order[1] <= err + 1e-6  # dropping the order can only lower the objective
    assert any_order[1] < err - 1e-3  # and here it does: the keys' best frames are out of order


def test_realism_leaves_out_the_query_files(ds):
    real = HeldOutRealism(ds, every=1)
    test = ds.window_indices("test")
    x = ds.windows(test[:1])
    file_of = ds.arrays["seq_file"][ds.arrays["win_seq"]]
    other = [int(w) for w in ds.window_indices("train") if file_of[w] != file_of[test[0]]][:1]
    assert real(x, other)[0] == pytest.approx(0.0, abs=1e-5)  # its own window is in the reference
    assert real(x, [int(test[0])])[0] > 0.1  # not once its file is left out
    assert real(x, [int(test[0])])[0] == pytest.approx(
        min(np.linalg.norm(x[0] - ds.windows(np.array([w]))[0]) for w in test if file_of[w] != file_of[test[0]]),
        rel=1e-4)


def test_edited_keys_turn_two_to_four_joints_by_the_angle(ds):
    spec = ds.spec
    window = ds.windows(ds.window_indices("test")[:1])[0].astype(np.float64)
    lrot, _ = decode_normalised(spec, window)
    frames = [4, 17]
    keys, poses, x = edited_keys(spec, window, frames, 20.0, np.random.default_rng(0), ["a", "b"])
    assert poses.shape == (2, spec.dim) and np.allclose(poses, x[frames])
    for k, f in zip(keys, frames):
        angle = np.degrees((Rotation.from_quat(k.local_rot) * Rotation.from_quat(lrot[f]).inv()).magnitude())
        turned = angle > 1e-6
        assert 2 <= turned.sum() <= 4 and np.allclose(angle[turned], 20.0, atol=1e-6)
        assert not turned[spec.root]  # only the joints the model moves (spec.joints) are edited
    untouched = [t for t in range(len(window)) if t not in frames]
    same = encode(spec, *decode_normalised(spec, window))[0]  # the round trip (the last frame's velocities are re-derived)
    assert np.allclose(x[untouched], same[untouched], atol=1e-6)
    assert np.abs(x[frames] - same[frames]).max() > 0.05
