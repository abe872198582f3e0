"""The Blender add-on, headless: Blender as a Python module (``bpy==4.5.*`` from PyPI, in its own
virtual environment ``.venv-blender``, which ``make test`` creates) runs tests/blender/addon_check.py
against a live ``dcmm serve`` started here on a free port: the add-on zip installs, its operators
fill motion through three keyframes of an imported BVH and through four over more than one clip,
sample a clip where the character stands, and join two takes by a transition; its errors are one
line each.

Skips, saying why, where that environment cannot be had (no Python 3.11, no bpy wheel)."""
from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLENDER_PY = Path(os.environ.get("DCMM_BLENDER_PYTHON", ROOT / ".venv-blender" / "bin" / "python"))
CHECK = ROOT / "tests" / "blender" / "addon_check.py"


def blender_python() -> Path:
    if not BLENDER_PY.exists():
        pytest.skip(f"no Blender Python at {BLENDER_PY}: `make test` creates .venv-blender with bpy==4.5.* "
                    "(needs python3.11 and the bpy wheel from PyPI)")
    r = subprocess.run([str(BLENDER_PY), "-c", "import bpy"], capture_output=True, text=True, timeout=300)
    if r.returncode:
        pytest.skip(f"bpy does not import in {BLENDER_PY}: {r.stderr.strip().splitlines()[-1:]}")
    return BLENDER_PY


def test_addon_zip_is_a_legacy_addon(tmp_path):
    from dcmm.cli import main

    assert main(["blender-addon", "--out", str(tmp_path / "dcmm_blender.zip")]) == 0
    with zipfile.ZipFile(tmp_path / "dcmm_blender.zip") as zf:
        names = zf.namelist()
        init = zf.read("dcmm_blender/__init__.py").decode()
        sources = "".join(zf.read(n).decode() for n in names)
    assert {"dcmm_blender/__init__.py", "dcmm_blender/operators.py", "dcmm_blender/client.py"} <= set(names)
    assert "bl_info" in init and '"blender": (4, 2, 0)' in init
    assert "import torch" not in sources and "import numpy" not in sources  # stdlib and Blender's own only
    for op in ("anim.dcmm_fill_keys", "anim.dcmm_sample", "anim.dcmm_transition"):
        assert f'bl_idname = "{op}"' in sources


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(port: int, env: dict) -> tuple[subprocess.Popen, str]:
    """`dcmm serve` on ``port`` from this environment; returns it once it printed its token line."""
    proc = subprocess.Popen([sys.executable, "-u", "-m", "dcmm.cli", "serve", "--port", str(port)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = []
    for line in proc.stdout:  # blocks until the server prints (no sleeps)
        seen.append(line)
        if line.startswith("token for scripts"):
            return proc, line.split(": ", 1)[1].split()[0]
    proc.wait(10)
    raise RuntimeError(f"dcmm serve exited ({proc.returncode}) before printing its token: {''.join(seen)[-2000:]}")


def wait_ready(url: str, proc: subprocess.Popen) -> None:
    """Until GET /api/info answers (uvicorn prints the token line before it listens)."""
    import httpx

    while proc.poll() is None:
        try:
            httpx.get(url + "/api/info", timeout=5).raise_for_status()
            return
        except httpx.TransportError:
            continue
    raise RuntimeError("dcmm serve exited before it answered")


def model_bvh(path: Path, seed: int = 3) -> None:
    """A 3 s take of the model's skeleton at 24 fps (a generated clip)."""
    from dcmm.generate import generate, sample_latents, write_motion
    from dcmm.modelfile import load_model

    m = load_model(None)
    write_motion(path, m.spec, generate(m.net, sample_latents(1, m.latent_dim, seed).numpy())[0], fps=24.0)


def heading(q) -> float:
    """The model's root heading (radians) of a root joint's local quaternion [x, y, z, w]."""
    import numpy as np

    from dcmm.modelfile import load_model
    from dcmm.search.warp import root_state

    spec = load_model(None).spec
    lrot = np.tile([0.0, 0.0, 0.0, 1.0], (1, spec.skeleton.num_joints, 1))
    lrot[0, spec.root] = q
    return float(root_state(spec, lrot, np.zeros((1, spec.skeleton.num_joints, 3)))[0][0])


def test_addon_headless(tmp_path):
    py = blender_python()
    from dcmm.blender import write_addon_zip

    zip_path = write_addon_zip(tmp_path / "dcmm_blender.zip")
    bvh, take_a, take_b = tmp_path / "take.bvh", tmp_path / "take_a.bvh", tmp_path / "take_b.bvh"
    for path, seed in ((bvh, 3), (take_a, 11), (take_b, 12)):
        model_bvh(path, seed)
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "config"), OMP_NUM_THREADS="1",
               BLENDER_USER_SCRIPTS=str(tmp_path / "blender-scripts"), BLENDER_USER_CONFIG=str(tmp_path / "blender-cfg"))
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server, token = start_server(port, env)
    try:
        wait_ready(url, server)
        assert token in (tmp_path / "config" / "dcmm" / f"server-{port}.json").read_text()  # what the add-on reads
        out = tmp_path / "result.json"
        r = subprocess.run([str(py), str(CHECK), str(zip_path), str(bvh), str(take_a), str(take_b), url, str(out)],
                           env=env, cwd=tmp_path, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    finally:
        server.terminate()
        server.wait(30)
    res = json.loads(out.read_text())
    (tmp_path / "figures.json").write_text(json.dumps(res, indent=1))
    print(json.dumps({"scale": res["scale"], "source_rotation_deg": res["source_rotation_deg"],
                      "key_errors": res["key_errors"], "long_key_errors": res["long"]["key_errors"],
                      "long_frame_range": res["long"]["frame_range"], "long_max_root_step_cm": max(res["long"]["root_steps_cm"]),
                      "transition": {k: res["transition"][k] for k in ("frame_range", "a_end_rotation_deg", "a_end_root_cm",
                                                                        "b_first_rotation_deg", "b_last_rotation_deg")},
                      "transition_max_root_step_cm": max(res["transition"]["root_steps_cm"])}, indent=1))
    # The errors, one line each, naming the problem.
    assert "refused the token" in res["error_token"]
    assert "no DCMM server answers" in res["error_no_server"]
    assert "no keyframes" in res["error_no_keys"] and "60 and 70" in res["error_no_keys"]
    assert "server error 422" in res["error_span"] and "over the limit of 16" in res["error_span"]  # the server's text
    assert "missing Hand_L" in res["error_bones"]
    assert "choose the action to go into" in res["error_no_target"]
    assert "select an armature" in res["error_no_armature"]
    assert all("\n" not in res[k] for k in res if k.startswith("error_"))
    # The fill: a new action, the old kept, keyed on every frame from the first to the last key.
    assert res["result"] == ["FINISHED"] and res["old_kept"] and res["new_action"] != res["old_action"]
    assert abs(res["scale"] - 0.01) < 1e-6
    assert max(res["source_rotation_deg"]) < 0.01  # keys read = the BVH's rotations (Blender's axes undone)
    for (x, y, z), (sx, sy, sz), shift in zip(res["root_keys"], res["source_roots"], res["shifts_cm"]):
        assert abs(x - sx - shift) < 0.01 and abs(y - sy) < 0.01 and abs(z - sz) < 0.01  # moved on the ground
    keys = res["keys"]
    first, last = keys[0], keys[2]
    assert res["frame_range"] == [first, last] and res["keyed_frames"] == list(range(first, last + 1))
    for k in res["key_errors"]:  # every joint's local rotation and the root's location meet the key
        assert k["max_rotation_deg"] < 0.1, k
        assert k["root_cm"] < 0.1, k  # placement at the first key (moved by 75 cm) and the later root keys
    steps = res["root_steps_cm"]
    assert len(steps) == last - first and max(steps) < 15.0  # continuous root: under 3.6 m/s at 24 fps
    # Four keys over 5.2 s (more than one 2.9 s clip): segments joined, every key met, the root continuous.
    long = res["long"]
    assert long["result"] == ["FINISHED"] and long["frame_range"] == [keys[0], keys[-1]]
    assert long["keyed_frames"] == list(range(keys[0], keys[-1] + 1))
    for k in long["key_errors"]:
        assert k["max_rotation_deg"] < 0.1 and k["root_cm"] < 0.1, k
    assert len(long["root_steps_cm"]) == keys[-1] - keys[0] and max(long["root_steps_cm"]) < 15.0
    # The sample: 70 frames (2.9 s at 24 fps) from the current frame, starting where the character stood.
    sample = res["sample"]
    assert sample["result"] == ["FINISHED"] and sample["frame_range"] == [40, 109] and sample["previous_kept"]
    assert abs(sample["first_root"][0] - sample["start_root"][0]) < 0.1  # ground x, z (cm, Y up)
    assert abs(sample["first_root"][2] - sample["start_root"][2]) < 0.1
    turn = heading(sample["first_rotations"]["Hips"]) - heading(sample["start_rotations"]["Hips"])
    assert abs(math.remainder(turn, 2 * math.pi)) < math.radians(0.1)
    assert max(sample["root_steps_cm"]) < 15.0
    # The transition: take A to 3 frames before its end, 69 frames of transition (2.9 s at 24 fps), then take B
    # from its 5th frame on, turned and moved.
    tr = res["transition"]
    (a0, a1), (b0, b1), (leave, enter) = tr["a_range"], tr["b_range"], tr["leave_enter"]
    assert {k: tr["placed"][k] for k in ("leave", "enter", "frames")} == {"leave": a1 - 3, "enter": b0 + 3, "frames": 70}
    assert tr["result"] == ["FINISHED"] and tr["takes_kept"]
    assert max(tr["source_rotation_deg"].values()) < 0.01  # the takes' own poses were read (not the rest pose)
    assert tr["b_motion_deg"] > 1.0  # and B moves: its first and last poses differ
    assert tr["frame_range"] == [a0, leave + 69 + (b1 - enter)]
    assert tr["keyed_frames"] == list(range(a0, tr["frame_range"][1] + 1))
    assert tr["a_end_rotation_deg"] < 0.1 and tr["a_end_root_cm"] < 0.1  # A's own frame where the transition starts
    assert tr["b_first_rotation_deg"] < 0.1 and tr["b_last_rotation_deg"] < 0.1  # B's joints, at its seam and end
    b_first, at_b, b_last, at_end = tr["b_moved_root_cm"]
    assert abs(math.dist(b_first, b_last) - math.dist(at_b, at_end)) < 0.1  # B moved rigidly
    assert max(tr["root_steps_cm"]) < 15.0  # A -> transition -> B with no jump
