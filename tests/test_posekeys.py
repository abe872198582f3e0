"""Keys as raw poses (dcmm.posekeys, POST /api/keypose/poses): the result starts where the first key
stands and meets every key exactly at the output rate, keys between the model's frames included,
keys over more than one clip too (segments, a continuous root); a sample placed at a pose and a
transition between two pose sequences (dcmm.poseclips, POST /api/sample/placed and
/api/transition/poses); bad requests get a 422 that names the problem."""
from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient  # noqa: E402

from dcmm.generate import clip_to_local, generate, sample_latents  # noqa: E402
from dcmm.io.bvh import parse_bvh  # noqa: E402
from dcmm.kinematics import motion_to_local, rotation_angle_deg  # noqa: E402
from dcmm.modelfile import load_model  # noqa: E402
from dcmm.posekeys import MAX_SEGMENTS, PoseKey, search_keys_of, search_segments, segment_starts  # noqa: E402
from dcmm.server.app import create_app  # noqa: E402
from dcmm.search.warp import root_state  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")
FPS = 24.0
KEY_FRAMES = [5, 31, 57]  # at 24 fps: 31 and 57 fall between the model's 10 fps frames


@functools.lru_cache(maxsize=1)
def _model():
    return load_model(None)


@pytest.fixture(scope="module")
def client():
    app = create_app(model=_model())
    return TestClient(app, headers={"X-DCMM-Token": app.state.token})


def moved_keys(spec, turn: float = 1.0, shift=(100.0, -50.0)):
    """Three poses of a generated clip at 24 fps, turned about the vertical and moved on the ground:
    (local quaternions (3, J, 4), root world positions (3, 3))."""
    x = generate(_model().net, sample_latents(1, _model().latent_dim, 3).numpy())[0]
    lrot, lpos, _ = clip_to_local(spec, x, FPS)
    R = Rotation.from_euler("Y", turn)
    rots, roots = [], []
    for f in KEY_FRAMES:
        q = lrot[f].copy()
        q[spec.root] = (R * Rotation.from_quat(q[spec.root])).as_quat()
        roots.append(R.apply(lpos[f, spec.root]) + [shift[0], 0.0, shift[1]])
        rots.append(q)
    return np.array(rots), np.array(roots)


def request(spec, rots, roots, **extra) -> dict:
    names = spec.skeleton.names
    keys = [{"frame": f - KEY_FRAMES[0], "rotations": {n: list(map(float, q[j])) for j, n in enumerate(names)},
             "root_location": list(map(float, p))} for f, q, p in zip(KEY_FRAMES, rots, roots)]
    return {"keys": keys, "fps": FPS, "out_fps": FPS, "method": "fast", "max_iter": 20} | extra


def run(client, body) -> tuple[dict, str]:
    r = client.post("/api/keypose/poses", json=body)
    assert r.status_code == 202, r.text
    job = r.json()
    while job["status"] in ("queued", "running"):
        job = client.get(f"/api/jobs/{job['id']}", params={"wait": 10}).json()
    assert job["status"] == "done", job
    result = client.get(f"/api/results/{job['result_id']}").json()
    return result, client.get(f"/api/results/{job['result_id']}/bvh").text


def test_pose_keys_met_exactly_and_placed(client):
    spec = _model().spec
    rots, roots = moved_keys(spec)
    result, text = run(client, request(spec, rots, roots))
    motion = parse_bvh(text, source="result")
    assert result["kind"] == "keyframes" and abs(motion.fps - FPS) < 1e-6
    lrot, lpos = motion_to_local(motion)
    frames = [f - KEY_FRAMES[0] for f in KEY_FRAMES]
    assert result["key_frames"] == frames
    for f, q, p in zip(frames, rots, roots):
        assert rotation_angle_deg(lrot[f], q).max() < 0.01  # every joint, through the BVH's 6 decimals
        _, _, gpos = root_state(spec, lrot[f:f + 1], lpos[f:f + 1])
        assert np.abs(gpos[0] - p).max() < 0.01  # root location (placement and later root keys)
    step = np.linalg.norm(np.diff(lpos[:, spec.root], axis=0), axis=-1)
    assert step.max() < 20.0  # continuous root: no jump of a metre between two 24 fps frames


def test_euler_input_gives_the_same_targets(client):
    spec = _model().spec
    rots, roots = moved_keys(spec)
    sk = spec.skeleton
    body = request(spec, rots, roots, rotation="euler")
    for key, q in zip(body["keys"], rots):
        key["rotations"] = {n: list(Rotation.from_quat(q[j]).as_euler(sk.rotation_order(j), degrees=True))
                            for j, n in enumerate(sk.names)}
    _, text = run(client, body)
    lrot, _ = motion_to_local(parse_bvh(text, source="result"))
    for f, q in zip(KEY_FRAMES, rots):
        assert rotation_angle_deg(lrot[f - KEY_FRAMES[0]], q).max() < 0.01


def test_bad_pose_keys_say_why(client):
    spec = _model().spec
    rots, roots = moved_keys(spec)
    body = request(spec, rots, roots)
    del body["keys"][1]["rotations"]["Hand_L"]
    r = client.post("/api/keypose/poses", json=body)
    assert r.status_code == 422 and "key 1" in r.text and "Hand_L" in r.text
    body = request(spec, rots, roots)
    body["keys"][2]["frame"] = 24 * 60  # a minute after the first key: more segments than one request may need
    r = client.post("/api/keypose/poses", json=body)
    assert r.status_code == 422 and f"over the limit of {MAX_SEGMENTS}" in r.json()["detail"]
    body = request(spec, rots, roots)
    body["keys"][0]["frame"], body["keys"][1]["frame"] = 10, 5
    assert client.post("/api/keypose/poses", json=body).status_code == 422
    body = request(spec, rots, roots, out_fps=10.0)  # DCC keys at 24 fps, frames 0 and 1: one 10 fps frame
    body["keys"][1]["frame"] = 1
    r = client.post("/api/keypose/poses", json=body)
    assert r.status_code == 422 and "key 0 (0.000 s) and key 1 (0.042 s) land on the same output frame 0" in r.text
    body = request(spec, rots, roots)
    body["keys"][0]["time"] = 0.0  # time 0 and a frame: "both", not "neither"
    r = client.post("/api/keypose/poses", json=body)
    assert r.status_code == 422 and "not both" in r.text, r.text
    body = request(spec, rots, roots)
    body["keys"][0]["rotations"]["Hips"] = [1e200, 0.0, 0.0, 1.0]  # a norm that overflows: still one rotation
    body["keys"][0]["root_location"] = [1e308, 0.0, 0.0]
    r = client.post("/api/keypose/poses", json=body)
    assert r.status_code == 422 and "root_location" in r.text and "1e+308" not in r.text, r.text


def test_openapi_documents_pose_keys_and_skeleton(client):
    doc = client.get("/openapi.json").json()
    assert "/api/keypose/poses" in doc["paths"] and "/api/skeleton" in doc["paths"]
    schemas = doc["components"]["schemas"]
    assert "root_location" in schemas["PoseKeySpec"]["properties"]
    assert {"/api/sample/placed", "/api/transition/poses"} <= set(doc["paths"])
    assert "a[-2]" in schemas["TransitionPosesRequest"]["properties"]["a"]["description"]
    assert "R_y(b_turn)" in schemas["TransitionPosesResponse"]["properties"]["b_turn_deg"]["description"]
    assert "segments" in schemas["PoseKeysRequest"]["properties"]["keys"]["description"]
    sk = client.get("/api/skeleton").json()
    assert sk["root"] == "Hips" and len(sk["offsets"]) == len(sk["joint_names"]) == len(sk["parents"])


def pose_json(spec, q, p) -> dict:
    return {"rotations": {n: list(map(float, q[j])) for j, n in enumerate(spec.skeleton.names)},
            "root_location": list(map(float, p))}


def world_root(spec, lrot, lpos):
    """(yaw (F,), root world positions (F, 3))."""
    yaw, _, gpos = root_state(spec, lrot, lpos)
    return yaw, gpos


def test_segments_cover_the_span():
    assert segment_starts(30, 0) == [0] and segment_starts(30, 29) == [0]
    assert segment_starts(30, 30) == [0, 26] and segment_starts(30, 55) == [0, 26]
    assert segment_starts(30, 56) == [0, 26, 52]
    assert segment_starts(30, 56, overlap=2) == [0, 28]


def test_search_segments_lands_keys_at_their_frames():
    """Timed keys over three clips: one search per segment, every key at its own frame of the joined
    clip, iterations counted over all segments."""
    m = _model()
    spec = m.spec
    x = generate(m.net, sample_latents(1, m.latent_dim, 3).numpy())[0]
    lrot, lpos, _ = clip_to_local(spec, x)
    keys = search_keys_of(spec, [PoseKey(time=t, lrot=lrot[f], root_pos=lpos[f, spec.root])
                                 for t, f in [(0.0, 3), (2.0, 12), (5.5, 25), (6.0, 8)]])
    assert [k.frame for k in keys] == [0, 20, 55, 60]
    seen = []
    from dcmm.search import method_config
    cfg = method_config("fast", max_iter=5)
    r = search_segments(m.net, spec, keys, cfg, callback=lambda it, best: seen.append(it) and False)
    assert r.z is None and len(r.clip) == 30 + 2 * 26
    assert r.key_frames == [0, 20, 55, 60]
    assert seen == sorted(seen) and seen[-1] == r.iterations and r.iterations > cfg.budget
    one = search_segments(m.net, spec, keys[:2], cfg)
    assert one.z is not None and len(one.clip) == 30  # within one clip: the plain search


def test_keys_over_several_clips_met_with_a_continuous_root(client):
    """Four keys over 7.5 s (three segments) on a path walked at 1 m/s: each key met, the root
    continuous at the seams and at the keys, and the job counts every segment's iterations."""
    spec = _model().spec
    rots, _ = moved_keys(spec)
    frames = [0, 60, 120, 180]  # 24 fps: 0, 2.5, 5 and 7.5 s
    roots = [np.array([100.0 * f / FPS, 90.0, 20.0]) for f in frames]
    poses = [rots[0], rots[1], rots[2], rots[0]]
    body = {"keys": [{"frame": f} | pose_json(spec, q, p) for f, q, p in zip(frames, poses, roots)],
            "fps": FPS, "out_fps": FPS, "method": "fast", "max_iter": 20}
    r = client.post("/api/keypose/poses", json=body)
    assert r.status_code == 202 and r.json()["max_iter"] == 3 * 20, r.text
    job = r.json()
    while job["status"] in ("queued", "running"):
        job = client.get(f"/api/jobs/{job['id']}", params={"wait": 10}).json()
    assert job["status"] == "done", job
    result = client.get(f"/api/results/{job['result_id']}").json()
    assert result["key_frames"] == frames and not result["has_latent"]
    lrot, lpos = motion_to_local(parse_bvh(client.get(f"/api/results/{job['result_id']}/bvh").text, source="r"))
    assert len(lrot) >= frames[-1] + 1
    for f, q, p in zip(frames, poses, roots):
        assert rotation_angle_deg(lrot[f], q).max() < 0.01
        assert np.abs(world_root(spec, lrot[f:f + 1], lpos[f:f + 1])[1][0] - p).max() < 0.01
    steps = np.linalg.norm(np.diff(world_root(spec, lrot, lpos)[1], axis=0), axis=-1)
    assert steps.max() < 15.0, steps.max()  # under 3.6 m/s at 24 fps, after the last key too
    turn = np.abs(np.angle(np.exp(1j * np.diff(world_root(spec, lrot, lpos)[0]))))
    assert np.degrees(turn).max() < 30.0  # no heading flip at a seam


def test_sample_placed_starts_at_the_pose(client):
    """The seed's first sample, turned and moved so that its first frame stands at the start pose's
    root ground position and heading; its joints are the sample's own."""
    spec = _model().spec
    rots, roots = moved_keys(spec, turn=2.0, shift=(300.0, 150.0))
    r = client.post("/api/sample/placed", json={"seed": 5, "out_fps": FPS, "start": pose_json(spec, rots[1], roots[1])})
    assert r.status_code == 200, r.text
    assert r.json()["has_latent"] and r.json()["frames"] == 70
    lrot, lpos = motion_to_local(parse_bvh(r.json()["bvh"], source="placed"))
    sid = client.post("/api/sample", json={"n": 1, "seed": 5}).json()["results"][0]["id"]
    lrot0, lpos0 = motion_to_local(parse_bvh(client.get(f"/api/results/{sid}/bvh", params={"fps": FPS}).text, "s"))
    others = [j for j in range(spec.skeleton.num_joints) if j != spec.root]
    assert rotation_angle_deg(lrot[:, others], lrot0[:, others]).max() < 0.01
    yaw, gpos = world_root(spec, lrot, lpos)
    yaw_k = world_root(spec, rots[1:2], lpos[:1])[0]  # the heading is the root rotation's alone
    assert abs(np.angle(np.exp(1j * (yaw[0] - yaw_k[0])))) < 1e-6
    assert np.abs(gpos[0, [0, 2]] - roots[1][[0, 2]]).max() < 0.01
    steps0 = np.linalg.norm(np.diff(world_root(spec, lrot0, lpos0)[1], axis=0), axis=-1)
    assert np.allclose(np.linalg.norm(np.diff(gpos, axis=0), axis=-1), steps0, atol=1e-3)  # moved rigidly
    bad = {"start": pose_json(spec, rots[0], roots[0])}
    del bad["start"]["rotations"]["Hips"]
    r = client.post("/api/sample/placed", json=bad)
    assert r.status_code == 422 and "Hips" in r.json()["detail"]


def test_transition_between_poses_joins_the_takes(client):
    """a[-2] is the transition's first frame (placed there), b[1] its last (every joint; B turned and
    moved by the answer's b_turn_deg and b_shift), and the root is continuous from A through the
    transition into the moved B: a[:-2] ++ X ++ b[2:]."""
    m = _model()
    spec = m.spec
    xs = generate(m.net, sample_latents(2, m.latent_dim, 7).numpy())
    (la, pa, _), (lb, pb, _) = clip_to_local(spec, xs[0]), clip_to_local(spec, xs[1])  # the model's 10 fps
    R = Rotation.from_euler("Y", 2.0)  # B stands elsewhere, facing elsewhere
    lb[:, spec.root] = (R * Rotation.from_quat(lb[:, spec.root])).as_quat()
    pb[:, spec.root] = R.apply(pb[:, spec.root]) + [300.0, 0.0, -200.0]
    body = {"a": [pose_json(spec, q, p) for q, p in zip(la, pa[:, spec.root])],
            "b": [pose_json(spec, q, p) for q, p in zip(lb, pb[:, spec.root])]}
    r = client.post("/api/transition/poses", json=body)
    assert r.status_code == 200, r.text
    ans = r.json()
    lrot, lpos = motion_to_local(parse_bvh(ans["bvh"], source="transition"))
    assert len(lrot) == ans["frames"] == 30 and ans["fps"] == spec.fps  # one clip (out_fps: the model's)
    assert rotation_angle_deg(lrot[0], la[-2]).max() < 0.01
    assert np.abs(lpos[0, spec.root] - pa[-2, spec.root]).max() < 0.01
    Rb = Rotation.from_euler("Y", np.radians(ans["b_turn_deg"]))
    lb[:, spec.root] = (Rb * Rotation.from_quat(lb[:, spec.root])).as_quat()
    pb[:, spec.root] = Rb.apply(pb[:, spec.root]) + ans["b_shift"]
    assert rotation_angle_deg(lrot[-1], lb[1]).max() < 0.01  # every joint, the root's turn included
    assert np.abs(lpos[-1, spec.root] - pb[1, spec.root]).max() < 0.01
    path = np.concatenate([pa[:-2, spec.root], lpos[:, spec.root], pb[2:, spec.root]])
    assert np.linalg.norm(np.diff(path, axis=0), axis=-1).max() < 36.0  # under 3.6 m/s at 10 fps
    r = client.post("/api/transition/poses", json=body | {"out_fps": FPS, "a": body["a"][-1:], "b": body["b"][:1]})
    assert r.status_code == 200 and r.json()["frames"] == 70  # one pose each (held), 2.9 s at 24 fps
    body["b"][0]["rotations"]["Nope"] = [0.0, 0.0, 0.0, 1.0]
    r = client.post("/api/transition/poses", json=body)
    assert r.status_code == 422 and "b[0]" in r.json()["detail"] and "Nope" in r.json()["detail"]


def test_a_quaternion_of_any_scale_is_its_rotation():
    """[1e200, 0, 0, 1] is the half turn about X (its norm overflowed to infinity and divided it to zero:
    a 500); one too small to have a direction is still refused."""
    from dcmm.errors import InputError
    from dcmm.posekeys import rotations_from

    spec = _model().spec
    names = spec.skeleton.names
    rots = {n: [0.0, 0.0, 0.0, 1.0] for n in names}
    rots[names[1]] = [1e200, 0.0, 0.0, 1.0]
    q = rotations_from(spec, rots, "quaternion", "key 0")
    np.testing.assert_allclose(q[1], [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    rots[names[1]] = [3e-308, 0.0, 0.0, 3e-308]
    np.testing.assert_allclose(rotations_from(spec, rots, "quaternion", "key 0")[1], [0.5 ** 0.5, 0, 0, 0.5 ** 0.5])
    rots[names[1]] = [0.0, 0.0, 0.0, 0.0]
    with pytest.raises(InputError, match="non-zero quaternion"):
        rotations_from(spec, rots, "quaternion", "key 0")


def test_dcc_keys_one_frame_apart_share_a_model_frame_and_are_both_met(client):
    """Keys at 24 fps frames 0 and 1 are one 10 fps model frame: the search takes both as targets there,
    and the warp meets each on its own output frame (a check of timed keys failed this job)."""
    spec = _model().spec
    rots, roots = moved_keys(spec)
    body = request(spec, rots, roots)
    body["keys"] = body["keys"][:2]
    body["keys"][1]["frame"] = 1
    result, text = run(client, body)
    assert result["key_frames"] == [0, 1]
    lrot, _ = motion_to_local(parse_bvh(text, source="result"))
    for f, q in zip((0, 1), rots[:2]):
        assert rotation_angle_deg(lrot[f], q).max() < 0.01
