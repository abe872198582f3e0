"""The Blender add-on, headless: Blender as a Python module (``bpy==4.5.*`` from PyPI, in its own
virtual environment ``.venv-blender``, which ``make test`` creates) runs tests/blender/fill_keys_check.py
against a live ``dcmm serve`` started here on a free port: the add-on zip installs, its operator
fills motion through three keyframes of an imported BVH, and its errors are one line each.

Skips, saying why, where that environment cannot be had (no Python 3.11, no bpy wheel)."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLENDER_PY = Path(os.environ.get("DCMM_BLENDER_PYTHON", ROOT / ".venv-blender" / "bin" / "python"))
CHECK = ROOT / "tests" / "blender" / "fill_keys_check.py"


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


def model_bvh(path: Path) -> None:
    """A 3 s take of the model's skeleton at 24 fps (a generated clip)."""
    from dcmm.generate import generate, sample_latents, write_motion
    from dcmm.modelfile import load_model

    m = load_model(None)
    write_motion(path, m.spec, generate(m.net, sample_latents(1, m.latent_dim, 3).numpy())[0], fps=24.0)


def test_fill_keys_headless(tmp_path):
    py = blender_python()
    from dcmm.blender import write_addon_zip

    zip_path = write_addon_zip(tmp_path / "dcmm_blender.zip")
    bvh = tmp_path / "take.bvh"
    model_bvh(bvh)
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "config"), OMP_NUM_THREADS="1",
               BLENDER_USER_SCRIPTS=str(tmp_path / "blender-scripts"), BLENDER_USER_CONFIG=str(tmp_path / "blender-cfg"))
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server, token = start_server(port, env)
    try:
        wait_ready(url, server)
        assert token in (tmp_path / "config" / "dcmm" / f"server-{port}.json").read_text()  # what the add-on reads
        out = tmp_path / "result.json"
        r = subprocess.run([str(py), str(CHECK), str(zip_path), str(bvh), url, str(out)], env=env, cwd=tmp_path,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    finally:
        server.terminate()
        server.wait(30)
    res = json.loads(out.read_text())
    print(json.dumps({k: res[k] for k in ("scale", "source_rotation_deg", "key_errors", "frame_range", "server_warp")}, indent=1))
    # The errors, one line each, naming the problem.
    assert "refused the token" in res["error_token"]
    assert "no DCMM server answers" in res["error_no_server"]
    assert "no keyframes" in res["error_no_keys"] and "60 and 70" in res["error_no_keys"]
    assert "not yet supported" in res["error_span"]
    assert "missing Hand_L" in res["error_bones"]
    assert "select an armature" in res["error_no_armature"]
    assert all("\n" not in res[k] for k in res if k.startswith("error_"))
    # The fill: a new action, the old kept, keyed on every frame from the first to the last key.
    assert res["result"] == ["FINISHED"] and res["old_kept"] and res["new_action"] != res["old_action"]
    assert abs(res["scale"] - 0.01) < 1e-6
    assert max(res["source_rotation_deg"]) < 0.01  # keys read = the BVH's rotations (Blender's axes undone)
    first, last = res["keys"][0], res["keys"][-1]
    assert res["frame_range"] == [first, last] and res["keyed_frames"] == list(range(first, last + 1))
    for k in res["key_errors"]:  # every joint's local rotation and the root's location meet the key
        assert k["max_rotation_deg"] < 0.1, k
        assert k["root_cm"] < 0.1, k  # placement at the first key (moved by 75 cm) and the later root keys
    steps = res["root_steps_cm"]
    assert len(steps) == last - first and max(steps) < 15.0  # continuous root: under 3.6 m/s at 24 fps
