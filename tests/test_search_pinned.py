"""Pinned outputs: the search, interpolation, transition and compose commands give bit-identical BVH
text and latents from one release to the next.

Every case runs a ``dcmm`` command in-process, on the tiny seeded generator of tests/test_edit.py (saved
as a model file) or on the shipped model, and compares the SHA-256 of what it wrote (the BVH text, the
latent file's z and detail code) with a constant captured from the code before the search API was
reorganised. A refactor that changes any number a user gets fails here. Recaptured once since, on
purpose: the searched transition's edge frames, low-pass and pinned feet (the default transition and
the compose cases that use it; the paper's transition and timelines are unchanged); the interpolate
cases, once interpolated clips were finished by default as transitions are (dcmm.interpolation); and
the continuous compose cases, once their key segments' keys were met exactly (the exact-key warp, as
in keypose); and every shipped and server case once the default model became the wide generator
(tiny cases unchanged), and again for the 179,731-step, the 280,000-step and the 306,000-step
defaults; the tiny refine case once --max-iter capped the refinement's steps too, four tiny
keypose cases once a free key could no longer land on the timed key's frame, and every case that writes
an offset of more than 9 decimals or a frame time other than 0.1 once the writer wrote them exactly (the
frame values are unchanged: compared line by line with the previous writer's files). Torch runs on one
thread, so that the constants
do not depend on the machine's core count (the searches set one thread anyway), and on AVX2 kernels
(tests/conftest.py pins x86 machines to them: AVX-512 kernels round differently and changed 13 tiny cases).

To recapture after a deliberate change of results: ``DCMM_PIN_CAPTURE=FILE pytest tests/test_search_pinned.py``
writes the new hashes to FILE as JSON; say in the commit why the numbers changed.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from dcmm.cli import main
from dcmm.generate import sample_latents, save_latent, write_motion
from dcmm.modelfile import DEFAULT_MODEL, save_model
from tests.test_edit import G, latent, spec  # noqa: F401  (the tiny seeded generator and its fixtures)

# The tiny model's clip is G(latent(3)); keys are its frames. Latent A carries a detail code.
TINY_KEYS = ["--key", "{clip}:3", "--key", "{clip}:20", "--key", "{clip}:9@4"]
SHIPPED_KEYS = ["--key", "{clip}:5", "--key", "{clip}:22"]

# name -> (model: "tiny" or "shipped", command line; {clip}, {a}, {b}, {timeline_*} name fixture files)
CASES: dict[str, tuple[str, list[str]]] = {
    **{f"tiny keypose {m}": ("tiny", ["keypose", *TINY_KEYS, "--method", m, "--max-iter", "20", "--seed", "1",
                                                  "--detail-weight", "1"])  # a light penalty: this G uses the code
       for m in ("precise", "fast", "paper", "restarts", "refine", "gradient")},
    "tiny keypose default": ("tiny", ["keypose", *TINY_KEYS, "--max-iter", "20"]),
    "tiny keypose overrides": ("tiny", ["keypose", *TINY_KEYS, "--method", "precise", "--restarts", "2",
                                        "--screen", "32", "--grad-steps", "15", "--detail-steps", "10",
                                        "--detail-weight", "1", "--detail-accel", "0", "--weighting", "degrees",
                                        "--seed", "4", "--prior", "0.01"]),
    "tiny keypose cma flags": ("tiny", ["keypose", *TINY_KEYS, "--method", "paper", "--popsize", "6", "--sigma",
                                        "0.7", "--max-iter", "12", "--tol", "0", "--restarts", "2", "--refine", "5",
                                        "--patience", "4", "--diagonal", "--seed", "2"]),
    "tiny keypose any order, position key, raw": (
        "tiny", ["keypose", "--key", "{clip}:20", "--key", "{clip}:3", "--pos", "Head:*:5,120,3", "--any-order",
                 "--joints", "UpperLeg_L", "LowerLeg_L", "root", "--method", "fast", "--max-iter", "25",
                 "--no-exact", "--fps", "30", "--seed", "3"]),
    "tiny interpolate": ("tiny", ["interpolate", "{a}", "{b}", "--t", "0.3"]),
    "tiny interpolate 24 fps cleanup": ("tiny", ["interpolate", "{a}", "{b}", "--t", "0.8", "--fps", "24",
                                                 "--cleanup"]),
    "tiny transition paper": ("tiny", ["transition", "{a}", "{b}", "--via", "paper"]),
    "tiny transition default": ("tiny", ["transition", "{a}", "{b}", "--seed", "2"]),
    "tiny transition default whole": ("tiny", ["transition", "{a}", "{b}", "--whole", "--fps", "30"]),
    "tiny compose continuous": ("tiny", ["compose", "{timeline_continuous}", "--max-iter", "15", "--seed", "1"]),
    "tiny compose transitions paper": ("tiny", ["compose", "{timeline_paper}", "--max-iter", "15"]),
    "tiny compose transitions search": ("tiny", ["compose", "{timeline_search}", "--method", "fast",
                                                 "--max-iter", "15"]),
    "shipped keypose default": ("shipped", ["keypose", *SHIPPED_KEYS]),
    "shipped keypose fast": ("shipped", ["keypose", *SHIPPED_KEYS, "--key", "{clip}:14@14", "--method", "fast",
                                         "--seed", "5", "--fps", "30"]),
    "shipped keypose paper": ("shipped", ["keypose", *SHIPPED_KEYS, "--method", "paper", "--max-iter", "15"]),
    "shipped interpolate": ("shipped", ["interpolate", "{a}", "{b}", "--t", "0.5"]),
    "shipped transition paper": ("shipped", ["transition", "{a}", "{b}", "--via", "paper"]),
    "shipped transition default": ("shipped", ["transition", "{a}", "{b}"]),
    "shipped compose continuous": ("shipped", ["compose", "{timeline_continuous}"]),
    "shipped compose transitions paper": ("shipped", ["compose", "{timeline_paper}", "--method", "fast"]),
}

# SHA-256 (first 24 hex digits) of each case's outputs, captured at commit 61a57a8 (the shipped and
# server cases recaptured when the 179,731-step model became the default, and again for the 280,000-step
# one; the tiny cases unchanged).
EXPECTED: dict[str, str] = {
    "server keypose cma": "579455c793c2069d33432a74",
    "server keypose default": "1b3f34572b3e5b195f3b5484",
    "server keypose fields": "9a56167e8c1a7767359439f3",
    "shipped compose continuous": "429e525ce23f2f42c9ed5e28",
    "shipped compose transitions paper": "80aba8721cc722c050f542a0",
    "shipped interpolate": "58dff290cc2f426d927da7f6",
    "shipped keypose default": "1c8e334f340778f36145a3f7",
    "shipped keypose fast": "6353e39c42cb473ca1b86cc1",
    "shipped keypose paper": "008e96e5c4717784d4a65958",
    "shipped transition default": "efa69fa8fa1c9b7a874c3e97",
    "shipped transition paper": "9e18f51a4b90de887e6ad1a9",
    "tiny compose continuous": "22b828052438e78f79896d40",
    "tiny compose transitions paper": "d7a64b5b318f9b7325238669",
    "tiny compose transitions search": "53565538eb86f988e06d65e9",
    "tiny interpolate": "ade6134ad54038124cf51b8b",
    "tiny interpolate 24 fps cleanup": "5d4748171672b44b6f1440f2",
    "tiny keypose any order, position key, raw": "51a78428e7aa3d118b264f97",
    "tiny keypose cma flags": "29d97175be1fbaf2f6651c1e",
    "tiny keypose default": "08ce1eb2962e985443cedd39",
    "tiny keypose fast": "3c6670ae58dc3623abafe088",
    "tiny keypose gradient": "51e298cd4213a784eb56f94d",
    "tiny keypose overrides": "4666cd89887d2679293d40b5",
    "tiny keypose paper": "12c2bd82342d69ab6eeec463",
    "tiny keypose precise": "e867382a894db1d98b3146f5",
    "tiny keypose refine": "374c9269c3a49c28103e9f70",
    "tiny keypose restarts": "669d5bdb9c337faf6dc07e46",
    "tiny transition default": "f39579a20c965b007be53af4",
    "tiny transition default whole": "6e40720563d53081ccb078d5",
    "tiny transition paper": "9ea5a27baceaa7c1ed296cb9",
}


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _timelines(folder: Path, clip: str) -> dict[str, str]:
    """Timeline files over latents a, b and keys of ``clip``, one per compose mode."""
    segments = [{"latent": "a.latent.json"}, {"keys": [f"{clip}:12", f"{clip}:25"]}, {"latent": "b.latent.json"}]
    files = {}
    for name, extra in (("continuous", {"overlap": 4}), ("paper", {"mode": "transitions", "via": "paper", "overlap": 4}),
                        ("search", {"mode": "transitions", "via": "search"})):  # searched seams have no overlap
        segs = [dict(s) for s in segments]
        if name != "continuous":
            segs[1]["hold"] = True
        path = folder / f"timeline_{name}.json"
        path.write_text(json.dumps({**extra, "segments": segs}))
        files[f"timeline_{name}"] = str(path)
    return files


@pytest.fixture(scope="module")
def workspaces(G, spec, tmp_path_factory):  # noqa: F811
    """Per model: its file and the fixture files its commands name."""
    from dcmm.modelfile import load_model

    out = {}
    tiny = tmp_path_factory.mktemp("pinned_tiny")
    model = tiny / "tiny.safetensors"
    save_model(model, "dcmm", G, spec, {"steps": 0})
    with torch.no_grad():
        clip = G(torch.tensor(latent(3)[None], dtype=torch.float32))[0].numpy().astype(np.float64)
    write_motion(tiny / "clip.bvh", spec, clip)
    detail = np.random.default_rng(0).normal(0.0, 0.3, G.detail_shape)
    save_latent(tiny / "a.latent.json", latent(10), detail)
    save_latent(tiny / "b.latent.json", latent(11))
    out["tiny"] = {"model": str(model), "clip": str(tiny / "clip.bvh"), "a": str(tiny / "a.latent.json"),
                   "b": str(tiny / "b.latent.json"), **_timelines(tiny, "clip.bvh")}

    shipped = tmp_path_factory.mktemp("pinned_shipped")
    m = load_model(DEFAULT_MODEL)
    z = sample_latents(3, m.latent_dim, seed=7).numpy().astype(np.float64)
    with torch.no_grad():
        clips = m.net(torch.tensor(z, dtype=torch.float32)).numpy().astype(np.float64)
    write_motion(shipped / "clip.bvh", m.spec, clips[2])
    save_latent(shipped / "a.latent.json", z[0], model=m)
    save_latent(shipped / "b.latent.json", z[1], model=m)
    out["shipped"] = {"model": str(DEFAULT_MODEL), "clip": str(shipped / "clip.bvh"),
                      "a": str(shipped / "a.latent.json"), "b": str(shipped / "b.latent.json"),
                      **_timelines(shipped, "clip.bvh")}
    return out


def _digest(bvh: Path) -> str:
    """SHA-256 of the BVH text and, when the command wrote one, its latent file's z and detail code."""
    h = hashlib.sha256(bvh.read_bytes())
    latent_file = bvh.with_suffix(".latent.json")
    if latent_file.exists():
        d = json.loads(latent_file.read_text())
        h.update(np.asarray(d["z"], np.float64).tobytes())
        if d.get("detail") is not None:
            h.update(np.asarray(d["detail"], np.float64).tobytes())
    return h.hexdigest()[:24]


@pytest.mark.parametrize("case", list(CASES))
def test_outputs_are_pinned(case, workspaces, tmp_path, capsys):
    model, argv = CASES[case]
    files = workspaces[model]
    out = tmp_path / "out.bvh"
    args = [a.format(**files) for a in argv] + ["--model", files["model"], "--out", str(out)]
    assert main(args) == 0, capsys.readouterr().err
    got = _digest(out)
    _check(case, got)


def _check(case: str, got: str) -> None:
    capture = os.environ.get("DCMM_PIN_CAPTURE")
    if capture:
        path = Path(capture)
        known = json.loads(path.read_text()) if path.exists() else {}
        path.write_text(json.dumps(known | {case: got}, indent=1, sort_keys=True))
        return
    assert got == EXPECTED[case], f"{case}: outputs changed ({got} != {EXPECTED[case]})"


# The editor's key-pose search (POST /api/keypose) on the shipped model: the request's defaults, and
# every search field it had set.
SERVER_CASES = {
    "server keypose default": {},
    "server keypose fields": {"method": "fast", "seed": 9, "max_iter": 40, "restarts": 3, "tol": 0.001,
                              "refine_steps": 0, "detail_steps": 12, "detail_weight": 50.0, "weighting": "degrees",
                              "prior": 0.002, "any_order": True, "exact": False},
    "server keypose cma": {"method": "paper", "seed": 2, "max_iter": 12, "popsize": 8, "sigma": 0.5,
                           "restarts": 2, "refine_steps": 4, "ordered": True},
}


@pytest.mark.parametrize("case", list(SERVER_CASES))
def test_server_search_is_pinned(case, workspaces):
    from dcmm.modelfile import load_model
    from dcmm.server.app import create_app
    from tests.test_server import authed

    with authed(create_app(model=load_model(DEFAULT_MODEL), job_time_limit_s=1e9)) as c:
        text = Path(workspaces["shipped"]["clip"]).read_text()
        clip = c.post("/api/clips", files={"file": ("clip.bvh", text, "text/plain")}).json()["id"]
        keys = [{"clip_id": clip, "frame": 5}, {"clip_id": clip, "frame": 22}, {"clip_id": clip, "frame": 14,
                                                                                "joints": ["root"]}]
        job = c.post("/api/keypose", json={"keys": keys} | SERVER_CASES[case])
        assert job.status_code == 202, job.text
        for _ in range(1000):  # no time limit: a slow machine must not stop the search early
            s = c.get(f"/api/jobs/{job.json()['id']}", params={"wait": 5}).json()
            if s["status"] not in ("queued", "running"):
                break
        assert s["status"] == "done", s
        rid = s["result_id"]
        h = hashlib.sha256(c.get(f"/api/results/{rid}/bvh").content)
        res = c.get(f"/api/results/{rid}").json()
    h.update(np.asarray(res["latent"], np.float64).tobytes())
    if res["detail"] is not None:
        h.update(np.asarray(res["detail"], np.float64).tobytes())
    _check(case, h.hexdigest()[:24])


def test_the_suite_runs_on_avx2_kernels_on_x86():
    """What the constants need (tests/conftest.py): torch dispatching to AVX2 kernels, not AVX-512."""
    import platform

    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("the pinning is for x86 machines")
    if os.environ.get("ATEN_CPU_CAPABILITY") != "avx2":
        pytest.skip(f"ATEN_CPU_CAPABILITY was exported as {os.environ.get('ATEN_CPU_CAPABILITY')!r}")
    assert torch.backends.cpu.get_cpu_capability() in ("AVX2", "DEFAULT")  # DEFAULT: a CPU without AVX2
    assert os.environ["NPY_DISABLE_CPU_FEATURES"] and os.environ["MKL_ENABLE_INSTRUCTIONS"] == "AVX2"
