"""Keys as raw poses (dcmm.posekeys, POST /api/keypose/poses): the result starts where the first key
stands and meets every key exactly at the output rate, keys between the model's frames included;
bad requests get a 422 that names the problem."""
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
    body["keys"][2]["frame"] = 200  # 8.1 s after the first key: beyond one 2.9 s clip
    r = client.post("/api/keypose/poses", json=body)
    assert r.status_code == 422 and "not yet supported" in r.json()["detail"]
    body = request(spec, rots, roots)
    body["keys"][0]["frame"], body["keys"][1]["frame"] = 10, 5
    assert client.post("/api/keypose/poses", json=body).status_code == 422


def test_openapi_documents_pose_keys_and_skeleton(client):
    doc = client.get("/openapi.json").json()
    assert "/api/keypose/poses" in doc["paths"] and "/api/skeleton" in doc["paths"]
    assert "root_location" in doc["components"]["schemas"]["PoseKeySpec"]["properties"]
    sk = client.get("/api/skeleton").json()
    assert sk["root"] == "Hips" and len(sk["offsets"]) == len(sk["joint_names"]) == len(sk["parents"])
