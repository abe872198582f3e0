"""The editing server (dcmm.server.app): every endpoint's happy path, every validation error,
path traversal, responsiveness during a search, cancel and time limits, and a schemathesis run
over the OpenAPI document asserting no 5xx.

All tests use the shipped model with small search budgets (max_iter 20 or so).
"""
from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
import threading
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

import httpx

with warnings.catch_warnings():  # starlette's TestClient prefers httpx2 now; httpx still works
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient  # noqa: E402

from dcmm.generate import clip_to_motion, generate, sample_latents  # noqa: E402
from dcmm.io.bvh import format_bvh, parse_bvh  # noqa: E402
from dcmm.modelfile import DEFAULT_MODEL, load_model  # noqa: E402
from dcmm.server.app import create_app  # noqa: E402
from tests.jobgate import JobGate  # noqa: E402
from tests.livesrv import live_server  # noqa: E402
from tests.synthetic import make_bvh_text  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")

FAST = {"max_iter": 20}


def authed(app, **kw) -> TestClient:
    """A test client that sends the server's master token (the client contract of every script)."""
    return TestClient(app, headers={"X-DCMM-Token": app.state.token}, **kw)


# ---------------------------------------------------------------- fixtures


@functools.lru_cache(maxsize=1)
def _shared_model():
    return load_model(None)


@pytest.fixture(scope="module")
def model():
    return _shared_model()


def model_bvh(model, seed: int = 3, fps: float | None = 30.0) -> str:
    """A BVH with the model's skeleton: a generated clip, written at ``fps``."""
    x = generate(model.net, sample_latents(1, model.latent_dim, seed))[0]
    return format_bvh(clip_to_motion(model.spec, x, fps))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory, model):
    """A data root (folder) with clips, a sub folder, an archive, a non-BVH file and an escaping link;
    beside it, outside the root, a secret clip that must never be served."""
    base = tmp_path_factory.mktemp("data")
    root = base / "root"
    (root / "sub").mkdir(parents=True)
    text = model_bvh(model, 1)
    (root / "walk.bvh").write_text(text)
    (root / "sub" / "inner.bvh").write_text(model_bvh(model, 2))
    (root / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n")
    (root / "notes.txt").write_text("not a clip")
    with zipfile.ZipFile(root / "pack.zip", "w") as zf:
        zf.writestr("clips/a.bvh", model_bvh(model, 4))
        zf.writestr("readme.txt", "hello")
    (base / "secret.bvh").write_text(text.replace("HIERARCHY", "HIERARCHY", 1) + "\n# SECRET-MARKER\n")
    try:
        (root / "link.bvh").symlink_to(base / "secret.bvh")
    except OSError:
        pass
    return root


@pytest.fixture(scope="module")
def app(model, data_dir):
    return create_app(DEFAULT_MODEL, data_dir, model=model)


@pytest.fixture(scope="module")
def client(app):
    with authed(app) as c:
        yield c


@pytest.fixture(scope="module")
def samples(client):
    r = client.post("/api/sample", json={"n": 3, "seed": 11})
    assert r.status_code == 200, r.text
    return [x["id"] for x in r.json()["results"]]


@pytest.fixture(scope="module")
def uploaded(client, model):
    r = client.post("/api/clips", files={"file": ("walk30.bvh", model_bvh(model, 5), "text/plain")})
    assert r.status_code == 200, r.text
    return r.json()


def wait_job(client, job_id: str, timeout: float = 60.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        s = client.get(f"/api/jobs/{job_id}").json()
        if s["status"] not in ("queued", "running"):
            return s
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not finish in {timeout} s")


def wait_status(client, job_id: str, status: str, timeout: float = 30.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        s = client.get(f"/api/jobs/{job_id}").json()
        if s["status"] == status:
            return s
        time.sleep(0.02)
    raise AssertionError(f"job {job_id} never reached {status!r}")


def detail(r) -> str:
    return str(r.json()["detail"])


LONG = {"max_iter": 2000, "tol": 0.0, "restarts": 4}  # runs for many seconds unless stopped


# ---------------------------------------------------------------- model, pages, docs


def test_info(client, model):
    d = client.get("/api/info").json()
    assert d["latent_dim"] == model.latent_dim == 50
    assert d["fps"] == 10.0 and d["frames"] == 30
    assert d["channel_names"] == model.spec.names
    assert d["joint_names"] == list(model.spec.skeleton.names)
    assert d["model"] == DEFAULT_MODEL.name
    assert d["limits"]["max_keys"] == 16 and d["limits"]["max_iter"] == 2000
    assert d["data_root"] is not None


def test_openapi_documents_every_endpoint(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for p in ["/api/info", "/api/sample", "/api/clips", "/api/data/clips", "/api/data/open", "/api/keypose",
              "/api/jobs/{job_id}", "/api/jobs/{job_id}/cancel", "/api/interpolate", "/api/transition",
              "/api/compose", "/api/results", "/api/results/{item_id}", "/api/results/{item_id}/bvh"]:
        assert p in paths, p
    keys = spec["components"]["schemas"]["KeyposeRequest"]["properties"]["keys"]
    assert keys["maxItems"] == 16


def test_editor_page_and_vendored_three(client):
    page = client.get("/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert '"three": "/vendor/three.module.min.js"' in page.text
    for url in ["/vendor/three.module.min.js", "/vendor/BVHLoader.js", "/vendor/OrbitControls.js",
                "/static/editor.js", "/static/editor.css"]:
        assert client.get(url).status_code == 200, url
    assert "http://" not in page.text and "https://" not in page.text  # nothing from the network
    assert page.headers["x-frame-options"] == "DENY"  # no other site's page frames the editor's buttons
    assert client.head("/").status_code == 200  # a HEAD (link checkers, curl -I) is no 405
    assert page.headers["content-security-policy"] == "frame-ancestors 'none'"


# ---------------------------------------------------------------- sample, results, BVH


def test_sample_results_and_bvh(client, samples, model):
    assert len(samples) == 3 and len(set(samples)) == 3
    d = client.get(f"/api/results/{samples[0]}").json()
    assert d["kind"] == "sample" and d["frames"] == 30 and d["fps"] == 10.0 and d["has_latent"]
    assert len(d["latent"]) == 50 and abs(np.linalg.norm(d["latent"]) - np.sqrt(50)) < 1e-3
    r = client.get(f"/api/results/{samples[0]}/bvh")
    assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
    m = parse_bvh(r.text)
    assert m.num_frames == 30 and abs(m.fps - 10) < 1e-6
    model.spec.check_skeleton(m.skeleton)
    m30 = parse_bvh(client.get(f"/api/results/{samples[0]}/bvh", params={"fps": 30}).text)
    assert abs(m30.fps - 30) < 1e-6 and 85 <= m30.num_frames <= 90
    listed = [x["id"] for x in client.get("/api/results").json()["results"]]
    assert set(samples) <= set(listed)


def test_sample_is_reproducible(client):
    a = client.post("/api/sample", json={"n": 1, "seed": 5}).json()["results"][0]["id"]
    b = client.post("/api/sample", json={"n": 1, "seed": 5}).json()["results"][0]["id"]
    assert a != b
    la = client.get(f"/api/results/{a}").json()["latent"]
    lb = client.get(f"/api/results/{b}").json()["latent"]
    assert la == lb


@pytest.mark.parametrize("body", [{"n": 0}, {"n": 65}, {"seed": -1}, {"n": "many"}, {"n": 2, "extra": 1}])
def test_sample_validation(client, body):
    r = client.post("/api/sample", json=body)
    assert r.status_code == 422 and r.json()["detail"]


@pytest.mark.parametrize("url", ["/api/results/nope", "/api/results/nope/bvh", "/api/jobs/nope",
                                 "/api/results/r000000000000"])
def test_unknown_ids_404(client, url):
    r = client.get(url)
    assert r.status_code == 404 and url.split("/")[3] in detail(r)


def test_unknown_job_cancel_404(client):
    assert client.post("/api/jobs/nope/cancel").status_code == 404


@pytest.mark.parametrize("fps", [0, -10, 241, "fast"])
def test_bvh_fps_validation(client, samples, fps):
    assert client.get(f"/api/results/{samples[0]}/bvh", params={"fps": fps}).status_code == 422


def test_store_is_bounded(model):
    from dcmm.server.app import item_bytes

    probe = authed(create_app(model=model))
    one = probe.post("/api/sample", json={"n": 1, "seed": 0}).json()["results"][0]["id"]
    size = item_bytes(probe.app.state.sessions.master.store.get(one))
    app = create_app(model=model, store_bytes=5 * size + size // 2)  # room for 5 samples, not 6
    with authed(app) as c:
        ids = [x["id"] for x in c.post("/api/sample", json={"n": 8, "seed": 0}).json()["results"]]
        assert [c.get(f"/api/results/{i}").status_code for i in ids] == [404] * 3 + [200] * 5
        assert len(c.get("/api/results").json()["results"]) == 5
        assert app.state.sessions.master.store.used_bytes <= app.state.sessions.master.store.budget_bytes


# ---------------------------------------------------------------- uploads


def test_upload_clip(uploaded, client, model):
    assert uploaded["kind"] == "clip" and uploaded["id"].startswith("c")
    assert abs(uploaded["fps"] - 30) < 1e-6 and uploaded["frames"] > 80
    assert uploaded["bvh"].startswith("HIERARCHY") and not uploaded["has_latent"]
    assert uploaded["label"] == "walk30.bvh"
    d = client.get(f"/api/results/{uploaded['id']}").json()
    assert d["latent"] is None and d["frames"] == uploaded["frames"]
    r = client.get(f"/api/results/{uploaded['id']}/bvh")
    assert r.text == uploaded["bvh"]  # the uploaded text itself
    r10 = parse_bvh(client.get(f"/api/results/{uploaded['id']}/bvh", params={"fps": 10}).text)
    assert abs(r10.fps - 10) < 1e-6 and abs(r10.num_frames - uploaded["frames"] / 3) <= 1


def test_upload_malformed_bvh_422(client):
    r = client.post("/api/clips", files={"file": ("bad.bvh", "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n", "text/plain")})
    assert r.status_code == 422
    assert "bad.bvh" in detail(r) and "line" in detail(r)  # BVHError names the file and the line


def test_upload_not_utf8_422(client):
    r = client.post("/api/clips", files={"file": ("bin.bvh", b"\xff\xfe\x00garbage", "application/octet-stream")})
    assert r.status_code == 422 and "UTF-8" in detail(r)


def test_upload_wrong_skeleton_422(client):
    text = make_bvh_text(5, frames=10, seed=1)
    r = client.post("/api/clips", files={"file": ("other.bvh", text, "text/plain")})
    assert r.status_code == 422
    assert "different skeleton from the model" in detail(r)  # the SkeletonMismatchError message


def test_upload_zero_frames_422(client, model):
    text = model_bvh(model)
    head = text[:text.index("MOTION")]
    empty = head + "MOTION\nFrames: 0\nFrame Time: 0.1\n"
    r = client.post("/api/clips", files={"file": ("empty.bvh", empty, "text/plain")})
    assert r.status_code == 422


def test_upload_oversize_413(client):
    big = b"#" * (5 * 1024 * 1024 + 1)  # just over the limit: caught while reading the file
    r = client.post("/api/clips", files={"file": ("big.bvh", big, "text/plain")})
    assert r.status_code == 413 and "limit" in detail(r)
    huge = b"#" * (7 * 1024 * 1024)  # far over: refused from Content-Length before parsing
    r = client.post("/api/clips", files={"file": ("huge.bvh", huge, "text/plain")})
    assert r.status_code == 413


def test_upload_missing_file_422(client):
    assert client.post("/api/clips").status_code == 422


def test_json_body_limit_413(client):
    r = client.post("/api/sample", content=b"{" + b" " * (2 * 1024 * 1024) + b"}",
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 413


# ---------------------------------------------------------------- data root


def test_data_list_folder(client):
    d = client.get("/api/data/clips").json()
    paths = [c["path"] for c in d["clips"]]
    assert "walk.bvh" in paths and "sub/inner.bvh" in paths and "pack.zip::clips/a.bvh" in paths
    assert "notes.txt" not in paths and "link.bvh" not in paths  # the link leads outside the root
    assert d["total"] == len(paths)
    f = client.get("/api/data/clips", params={"q": "INNER"}).json()
    assert [c["path"] for c in f["clips"]] == ["sub/inner.bvh"]
    p = client.get("/api/data/clips", params={"offset": 1, "limit": 1}).json()
    assert len(p["clips"]) == 1 and p["clips"][0]["path"] == paths[1]


@pytest.mark.parametrize("path", ["walk.bvh", "sub/inner.bvh", "pack.zip::clips/a.bvh", "./walk.bvh"])
def test_data_open(client, path):
    r = client.post("/api/data/open", json={"path": path})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["kind"] == "clip" and d["frames"] > 80 and abs(d["fps"] - 30) < 1e-6
    assert d["bvh"].startswith("HIERARCHY") and d["source"] == f"data:{path}"
    assert client.get(f"/api/results/{d['id']}").status_code == 200


def test_data_open_malformed_422(client):
    r = client.post("/api/data/open", json={"path": "broken.bvh"})
    assert r.status_code == 422 and "broken.bvh" in detail(r)


@pytest.mark.parametrize("path", ["nothing.bvh", "sub/none.bvh", "pack.zip::clips/none.bvh", "none.zip::a.bvh"])
def test_data_open_missing_404(client, path):
    assert client.post("/api/data/open", json={"path": path}).status_code == 404


def test_path_traversal_rejected(client, data_dir):
    secret = data_dir.parent / "secret.bvh"
    attempts = ["../secret.bvh", "sub/../../secret.bvh", "sub/../walk.bvh", "..\\secret.bvh", "../root/walk.bvh",
                str(secret), str(data_dir / "walk.bvh"), "/etc/passwd", "//etc/passwd", "\\etc\\passwd",
                "C:/Windows/win.ini", "~/secret.bvh", "pack.zip::../secret.bvh", "../pack.zip::clips/a.bvh",
                "walk.bvh\x00.txt", "notes.txt", "pack.zip::readme.txt"]
    if (data_dir / "link.bvh").is_symlink():
        attempts.append("link.bvh")  # inside by name, outside once resolved
    for path in attempts:
        r = client.post("/api/data/open", json={"path": path})
        assert r.status_code == 403, (path, r.status_code, r.text)
        assert "SECRET-MARKER" not in r.text and "root:" not in r.text
        assert "detail" in r.json()


def test_data_zip_root(model, data_dir, tmp_path):
    archive = tmp_path / "only.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("a/b.bvh", model_bvh(model, 8))
    with authed(create_app(model=model, data_root=archive)) as c:
        assert [x["path"] for x in c.get("/api/data/clips").json()["clips"]] == ["a/b.bvh"]
        assert c.post("/api/data/open", json={"path": "a/b.bvh"}).status_code == 200
        for bad in ["../only.zip", "/a/b.bvh", "a/../../x.bvh", "only.zip::a/b.bvh"]:
            assert c.post("/api/data/open", json={"path": bad}).status_code == 403, bad
        assert c.post("/api/data/open", json={"path": "a/c.bvh"}).status_code == 404


def test_no_data_root_404(model):
    with authed(create_app(model=model)) as c:
        assert c.get("/api/info").json()["data_root"] is None
        r = c.get("/api/data/clips")
        assert r.status_code == 404 and "--data" in detail(r)
        assert c.post("/api/data/open", json={"path": "a.bvh"}).status_code == 404


def test_data_root_lists_only_safe_bvh_members_of_every_archive(tmp_path):
    """Archive members with absolute, drive, NUL or '..' names, folders and non-BVH files are never
    listed; every archive of the folder is (not only the last); a file named .zip that is not one is skipped."""
    from dcmm.server.app import DataRoot
    root = tmp_path / "root"
    root.mkdir()
    (root / "a.bvh").write_text("x")
    with zipfile.ZipFile(root / "one.zip", "w") as zf:
        for name in ("ok/b.bvh", "/abs.bvh", "\\win.bvh", "C:/drive.bvh", "up/../../c.bvh", "dir.bvh/", "n.txt"):
            zf.writestr(zipfile.ZipInfo(name), "x")
    with zipfile.ZipFile(root / "two.zip", "w") as zf:
        zf.writestr("d.bvh", "x")
    (root / "fake.zip").write_text("not an archive")
    paths = [p for p, _ in DataRoot(root).entries()]
    assert paths == ["a.bvh", "one.zip::ok/b.bvh", "two.zip::d.bvh"]
    import dcmm.server.app as app_mod
    for bad in ("", "/a.bvh", "\\a.bvh", "a\x00.bvh", "C:x.bvh", "a/../b.bvh", "a\\..\\b.bvh"):
        assert not app_mod._safe_rel(bad), bad
    assert app_mod._safe_rel("ok/b.bvh") and app_mod._safe_rel("a..b.bvh")


def test_data_root_listing_is_cached_for_30_seconds(tmp_path, monkeypatch):
    from dcmm.server import app as app_mod
    root = tmp_path / "root"
    root.mkdir()
    (root / "a.bvh").write_text("x")
    now = [1000.0]
    monkeypatch.setattr(app_mod.time, "monotonic", lambda: now[0])
    dr = app_mod.DataRoot(root)
    assert dr._cache is None
    assert [p for p, _ in dr.entries()] == ["a.bvh"]
    (root / "b.bvh").write_text("x")
    now[0] += 29.9
    assert [p for p, _ in dr.entries()] == ["a.bvh"]  # still the cached listing
    now[0] += 0.2  # 30.1 s after the listing
    assert [p for p, _ in dr.entries()] == ["a.bvh", "b.bvh"]


def test_data_root_path_that_cannot_be_resolved_is_outside(tmp_path, monkeypatch):
    from dcmm.server.app import DataRoot
    dr = DataRoot(tmp_path)

    def fail(self, strict=False):
        raise OSError("loop")
    monkeypatch.setattr(Path, "resolve", fail)
    assert dr._inside(tmp_path / "x.bvh") is False


def _data_folder(tmp_path: Path) -> Path:
    """A folder root: clips, a text file, an archive, a non-zip '.zip', a corrupt member, a clip not
    in UTF-8, and links that resolve outside the root."""
    root, outside = tmp_path / "root", tmp_path / "outside"
    (root / "sub").mkdir(parents=True)
    outside.mkdir()
    (root / "a.bvh").write_text("HIERARCHY\n")
    (root / "sub" / "b.bvh").write_text("HIERARCHY\n")
    (root / "big.bvh").write_text("HIERARCHY\n" * 11)
    (root / "notes.txt").write_text("hello")
    (root / "latin1.bvh").write_bytes(b"HIERARCHY \xe9\n")
    (root / "fake.zip").write_text("not an archive")
    with zipfile.ZipFile(root / "x.zip", "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("m.bvh", "HIERARCHY\n")
        zf.writestr("huge.bvh", "HIERARCHY\n" * 11)
        zf.writestr("crc.bvh", "HIERARCHY CORRUPT MEMBER\n")
    raw = bytearray((root / "x.zip").read_bytes())
    at = raw.index(b"HIERARCHY CORRUPT")
    raw[at] ^= 0xFF  # the member's bytes no longer match its CRC
    (root / "x.zip").write_bytes(bytes(raw))
    (outside / "o.bvh").write_text("HIERARCHY\n")
    shutil.copy(root / "x.zip", outside / "o.zip")
    (root / "link.bvh").symlink_to(outside / "o.bvh")
    (root / "link.zip").symlink_to(outside / "o.zip")
    return root


@pytest.mark.parametrize("rel,status,says", [
    ("", 403, "is not a valid data path"),
    ("a\x00.bvh", 403, "is not a valid data path"),
    ("/etc/a.bvh", 403, "absolute paths are not allowed"),
    ("\\a.bvh", 403, "absolute paths are not allowed"),
    ("C:a.bvh", 403, "absolute paths are not allowed"),
    ("~/a.bvh", 403, "absolute paths are not allowed"),
    ("../a.bvh", 403, "'..' is not allowed"),
    ("sub/../../a.bvh", 403, "'..' is not allowed"),
    ("x.zip::../m.bvh", 403, "'..' is not allowed"),
    ("notes.txt", 403, "only .bvh files"),
    ("link.bvh", 403, "resolves outside the data root"),
    ("link.zip::m.bvh", 403, "resolves outside the data root"),
    ("missing.bvh", 404, "no such clip"),
    ("x.zip::nope.bvh", 404, "no such clip"),
    ("fake.zip::m.bvh", 404, "no such archive"),
    ("none.zip::m.bvh", 404, "no such archive"),
    ("big.bvh", 413, "bytes; clips larger than 100 bytes"),
    ("x.zip::huge.bvh", 413, "bytes; clips larger than 100 bytes"),
    ("x.zip::crc.bvh", 422, "the archive member cannot be read"),
    ("latin1.bvh", 422, "not a UTF-8 text file"),
])
def test_data_root_refusals_name_the_path_and_the_reason(tmp_path, rel, status, says):
    """Every refusal of the data root has its own status and names the path as the user gave it."""
    from fastapi import HTTPException

    from dcmm.server.dataroot import DataRoot
    dr = DataRoot(_data_folder(tmp_path), max_file_bytes=100)
    with pytest.raises(HTTPException) as e:
        dr.read(rel)
    assert e.value.status_code == status
    assert says in e.value.detail and (rel.replace("\x00", "") in e.value.detail or repr(rel) in e.value.detail)


def test_data_root_reads_a_clip_of_exactly_the_size_limit_and_archive_members(tmp_path):
    from dcmm.server.dataroot import DataRoot
    root = _data_folder(tmp_path)
    dr = DataRoot(root, max_file_bytes=len("HIERARCHY\n"))
    assert dr.read("a.bvh") == dr.read("sub/b.bvh") == dr.read("x.zip::m.bvh") == "HIERARCHY\n"


def test_a_zip_data_root_names_its_members_directly(tmp_path):
    from fastapi import HTTPException

    from dcmm.server.dataroot import DataRoot
    archive = _data_folder(tmp_path) / "x.zip"
    dr = DataRoot(archive)
    assert dr.read("m.bvh") == "HIERARCHY\n"
    with pytest.raises(HTTPException) as e:
        dr.read("x.zip::m.bvh")
    assert e.value.status_code == 403 and "the data root is one archive" in e.value.detail
    with pytest.raises(HTTPException) as e:
        dr.read("../m.bvh")
    assert e.value.status_code == 403 and "'../m.bvh'" in e.value.detail


@pytest.mark.parametrize("body", [{}, {"path": ""}, {"path": "x" * 1025}, {"path": 3}])
def test_data_open_validation(client, body):
    assert client.post("/api/data/open", json=body).status_code == 422


# ---------------------------------------------------------------- key-pose search


def test_keypose_job(client, samples, uploaded, model):
    keys = [{"clip_id": samples[0], "frame": 5},
            {"clip_id": uploaded["id"], "frame": 40, "target_frame": 20},
            {"clip_id": samples[1], "frame": 12, "joints": ["root", "UpperArm_L"]}]
    r = client.post("/api/keypose", json={"keys": keys, "seed": 1, **FAST})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["status"] in ("queued", "running") and job["max_iter"] == 40  # 20 steps on z + 20 on the detail code
    s = wait_job(client, job["id"])
    assert s["status"] == "done", s
    # the default method: 20 Adam steps on z, then 20 on the detail code
    assert s["iteration"] == 40 and s["best_error"] > 0 and s["stop_reason"] == "max_iter"
    res = client.get(f"/api/results/{s['result_id']}").json()
    assert res["kind"] == "keypose" and res["frames"] == 30 and len(res["latent"]) == 50
    assert np.shape(res["detail"]) == model.net.detail_shape == (128, 30)  # the shipped G's stage-4 width
    raw_finish = {"edge": 0, "smooth": 0.0, "free_feet": True}  # the clip as generated
    start = client.post("/api/interpolate", json={"a": s["result_id"], "b": samples[0], "t": 0.0, **raw_finish}).json()
    from dcmm.paths import decode_latents

    raw = decode_latents(model.net, np.asarray(res["latent"]), np.asarray(res["detail"]))[0]  # G(z, detail), before the warp
    same = clip_to_motion(model.spec, raw).values
    assert np.allclose(parse_bvh(start["bvh"]).values, same, atol=1e-3)  # edits carry the detail code
    warped = parse_bvh(client.get(f"/api/results/{s['result_id']}/bvh").text).values
    assert not np.allclose(warped, same, atol=1e-3)  # the result's own BVH meets its keys (dcmm.search.warp)
    assert len(res["key_frames"]) == 3 and res["key_frames"][1] == 20  # the timed key lands on its frame
    assert set(res["parents"]) == {samples[0], samples[1], uploaded["id"]}
    # each key's source and its warp, in request order (what the editor draws its ghosts from)
    assert res["meta"]["key_sources"] == [{"clip_id": k["clip_id"], "frame": k["frame"]} for k in keys]
    warp_keys = res["meta"]["warp"]["keys"]
    assert [w["frame"] for w in warp_keys] == res["key_frames"] and all(w["max_offset_deg"] >= 0 for w in warp_keys)
    assert res["meta"]["error"] == pytest.approx(s["best_error"])
    m = parse_bvh(client.get(f"/api/results/{s['result_id']}/bvh", params={"fps": 30}).text)
    assert abs(m.fps - 30) < 1e-6


def test_keypose_ordered_keys(client, samples):
    keys = [{"clip_id": samples[0], "frame": f} for f in (25, 5, 15)]
    job = client.post("/api/keypose", json={"keys": keys, **FAST}).json()  # ordered: the default
    s = wait_job(client, job["id"])
    assert s["status"] == "done", s
    f = client.get(f"/api/results/{s['result_id']}").json()["key_frames"]
    assert f[0] < f[1] < f[2]  # in the order given, not the sample's
    free = wait_job(client, client.post("/api/keypose", json={"keys": keys, "any_order": True, **FAST}).json()["id"])
    f = client.get(f"/api/results/{free['result_id']}").json()["key_frames"]
    assert f != sorted(f)  # the paper's objective: each key at its nearest frame (the sample's order)
    plain = wait_job(client, client.post("/api/keypose", json={"keys": keys[:1], "detail_steps": 0, **FAST}).json()["id"])
    assert plain["iteration"] == 20  # z only
    assert client.get(f"/api/results/{plain['result_id']}").json()["detail"] is None
    timed = [{"clip_id": samples[0], "frame": 3, "target_frame": 20}, {"clip_id": samples[0], "frame": 9, "target_frame": 10}]
    s = wait_job(client, client.post("/api/keypose", json={"keys": timed, **FAST}).json()["id"])
    assert client.get(f"/api/results/{s['result_id']}").json()["key_frames"] == [20, 10]  # timed keys: exempt


def test_keypose_progress_is_reported(model):
    gate = JobGate()
    with authed(create_app(model=model, on_progress=gate)) as c:
        sid = c.post("/api/sample", json={"n": 1}).json()["results"][0]["id"]
        job = c.post("/api/keypose", json={"keys": [{"clip_id": sid, "frame": 3}], **LONG}).json()
        try:
            seen = []
            for _ in range(3):
                held = gate.wait_held()
                s = c.get(f"/api/jobs/{job['id']}").json()
                assert s["status"] == "running" and s["iteration"] == held  # the count the worker is at
                assert s["best_error"] is not None and s["elapsed_s"] > 0
                seen.append(held)
                gate.step()
            assert seen == sorted(seen) and len(set(seen)) == 3  # the iteration count moves while it runs
        finally:
            c.post(f"/api/jobs/{job['id']}/cancel")
            gate.open()
        assert wait_job(c, job["id"])["status"] == "cancelled"


def keys_body(clip, n=1, **kw):
    return {"keys": [{"clip_id": clip, "frame": i % 30} for i in range(n)], **FAST, **kw}


@pytest.mark.parametrize("change, code, needle", [
    (lambda b: b.update(keys=b["keys"] * 17), 422, "16"),
    (lambda b: b.update(keys=[]), 422, "keys"),
    (lambda b: b.update(max_iter=2001), 422, "2000"),
    (lambda b: b.update(max_iter=0), 422, "max_iter"),
    (lambda b: b.update(restarts=9), 422, "restarts"),
    (lambda b: b.update(popsize=2), 422, "popsize"),
    (lambda b: b.update(sigma=0), 422, "sigma"),
    (lambda b: b.update(weighting="cubits"), 422, "weighting"),
    (lambda b: b.update(bogus=1), 422, "bogus"),
    (lambda b: b["keys"][0].update(frame=-1), 422, "frame"),
    (lambda b: b["keys"][0].update(frame=10_000), 422, "outside"),
    (lambda b: b["keys"][0].update(target_frame=30), 422, "outside the generated clip"),
    (lambda b: b["keys"][0].update(joints=["Tail"]), 422, "Tail"),
    (lambda b: b["keys"][0].update(clip_id="nope"), 404, "nope"),
])
def test_keypose_validation(client, samples, change, code, needle):
    body = keys_body(samples[0])
    change(body)
    r = client.post("/api/keypose", json=body)
    assert r.status_code == code, r.text
    assert needle in r.text


def test_keypose_key_from_uploaded_clip_validation(client, uploaded):
    r = client.post("/api/keypose", json=keys_body(uploaded["id"]) | {
        "keys": [{"clip_id": uploaded["id"], "frame": uploaded["frames"]}]})
    assert r.status_code == 422 and "outside" in detail(r)


def test_server_iteration_limit(model, samples, client):
    with authed(create_app(model=model, max_iter_limit=50)) as c:
        sid = c.post("/api/sample", json={"n": 1}).json()["results"][0]["id"]
        assert c.get("/api/info").json()["limits"]["max_iter"] == 50
        r = c.post("/api/keypose", json=keys_body(sid, max_iter=51))
        assert r.status_code == 422 and "limit of 50" in detail(r)


def test_job_long_poll(client, samples):
    job = client.post("/api/keypose", json=keys_body(samples[0], max_iter=10)).json()
    s = client.get(f"/api/jobs/{job['id']}", params={"wait": 30}).json()
    assert s["status"] == "done" and s["result_id"]  # answered when it ended (a 10-iteration job, not 30 s)
    assert client.get(f"/api/jobs/{job['id']}", params={"wait": 31}).status_code == 422


def test_cancel_running_job(model):
    gate = JobGate()
    with authed(create_app(model=model, on_progress=gate)) as c:
        sid = c.post("/api/sample", json={"n": 1}).json()["results"][0]["id"]
        job = c.post("/api/keypose", json={"keys": [{"clip_id": sid, "frame": 3}], **LONG}).json()
        held = gate.wait_held()
        assert c.get(f"/api/jobs/{job['id']}").json()["status"] == "running"
        r = c.post(f"/api/jobs/{job['id']}/cancel")
        gate.open()
        assert r.status_code == 200
        s = wait_job(c, job["id"])
        assert s["status"] == "cancelled" and s["result_id"] is None and s["stop_reason"] == "cancelled"
        assert s["iteration"] == held  # stopped at the iteration it was cancelled at
        # cancelling again, or a finished job, changes nothing
        assert c.post(f"/api/jobs/{job['id']}/cancel").json()["status"] == "cancelled"


def test_cancel_queued_job(model):
    gate = JobGate()
    with authed(create_app(model=model, on_progress=gate)) as c:
        sid = c.post("/api/sample", json={"n": 1}).json()["results"][0]["id"]
        body = {"keys": [{"clip_id": sid, "frame": 3}], **LONG}
        first = c.post("/api/keypose", json=body).json()
        gate.wait_held()  # the one worker is busy with the first job
        second = c.post("/api/keypose", json=body).json()
        try:
            assert c.get(f"/api/jobs/{second['id']}").json()["status"] == "queued"
            s = c.post(f"/api/jobs/{second['id']}/cancel").json()
            assert s["status"] == "cancelled"
        finally:
            c.post(f"/api/jobs/{first['id']}/cancel")
            gate.open()
        assert wait_job(c, first["id"])["status"] == "cancelled"
        s = wait_job(c, second["id"])
        assert s["status"] == "cancelled" and s["iteration"] == 0  # it never started


def test_job_time_limit(model):
    gate = JobGate()
    with authed(create_app(model=model, job_time_limit_s=0.5, clock=gate.clock, on_progress=gate)) as c:
        sid = c.post("/api/sample", json={"n": 1}).json()["results"][0]["id"]
        job = c.post("/api/keypose", json={"keys": [{"clip_id": sid, "frame": 3}], **LONG}).json()
        held = gate.wait_held()
        gate.now += 0.4  # within the limit: the job goes on
        gate.step()
        assert gate.wait_held() == held + 1
        gate.now += 0.2  # 0.6 s: past the limit
        gate.open()
        s = wait_job(c, job["id"])
        assert s["status"] == "done" and s["stop_reason"] == "time_limit" and s["result_id"]
        assert s["iteration"] == held + 1  # stopped at the first check past the limit, no stage after it


def test_job_queue_limit_429(model):
    gate = JobGate()
    with authed(create_app(model=model, max_pending_jobs=1, on_progress=gate)) as c:
        sid = c.post("/api/sample", json={"n": 1}).json()["results"][0]["id"]
        body = {"keys": [{"clip_id": sid, "frame": 3}], **LONG}
        first = c.post("/api/keypose", json=body).json()
        gate.wait_held()
        try:
            r = c.post("/api/keypose", json=body)
            assert r.status_code == 429 and "waiting" in detail(r)
        finally:
            c.post(f"/api/jobs/{first['id']}/cancel")
            gate.open()
        assert wait_job(c, first["id"])["status"] == "cancelled"


# ---------------------------------------------------------------- responsiveness (a real server)




def test_server_stays_responsive_during_search(model):
    # The job is held inside its search (in the worker thread, as a running search is): if a search
    # ran on the event loop, or held a lock the handlers need, every probe would time out.
    gate = JobGate()
    app = create_app(model=model, on_progress=gate)
    headers = {"X-DCMM-Token": app.state.token}
    with live_server(app) as url, httpx.Client(base_url=url, timeout=30, headers=headers) as http:
        sid = http.post("/api/sample", json={"n": 1}).json()["results"][0]["id"]
        job = http.post("/api/keypose", json={"keys": [{"clip_id": sid, "frame": 3}], **LONG}).json()
        try:
            gate.wait_held()
            errors = []

            def probe():
                try:
                    with httpx.Client(base_url=url, timeout=10, headers=headers) as other:
                        for _ in range(5):
                            r = other.get("/api/info")
                            assert r.status_code == 200 and r.json()["latent_dim"] == 50
                            assert other.get(f"/api/jobs/{job['id']}").json()["status"] == "running"
                except Exception as e:  # noqa: BLE001
                    errors.append(e)

            th = threading.Thread(target=probe)
            th.start()
            th.join(60)
            assert not th.is_alive() and not errors, errors
        finally:
            http.post(f"/api/jobs/{job['id']}/cancel")
            gate.open()
        assert wait_job(http, job["id"])["status"] == "cancelled"


def test_loopback_host_check(model):
    app = create_app(model=model, allowed_hosts=["127.0.0.1", "localhost"])
    with TestClient(app, base_url="http://evil.example") as c:
        assert c.get("/api/info").status_code == 400
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        assert c.get("/api/info").status_code == 200


# ---------------------------------------------------------------- interpolation, transition, timeline


def test_interpolate(client, samples):
    a, b = samples[0], samples[1]
    za = np.array(client.get(f"/api/results/{a}").json()["latent"])
    zb = np.array(client.get(f"/api/results/{b}").json()["latent"])
    r0 = client.post("/api/interpolate", json={"a": a, "b": b, "t": 0.0})
    assert r0.status_code == 200, r0.text
    d0 = r0.json()
    assert d0["kind"] == "interpolate" and d0["frames"] == 30 and d0["bvh"].startswith("HIERARCHY")
    assert np.allclose(client.get(f"/api/results/{d0['id']}").json()["latent"], za, atol=1e-6)
    d1 = client.post("/api/interpolate", json={"a": a, "b": b, "t": 1.0}).json()
    assert np.allclose(client.get(f"/api/results/{d1['id']}").json()["latent"], zb, atol=1e-6)
    assert parse_bvh(d0["bvh"]).num_frames == 30
    # previews do not crowd the session list; kept ones do
    listed = {x["id"] for x in client.get("/api/results").json()["results"]}
    assert d0["id"] not in listed
    kept = client.post("/api/interpolate", json={"a": a, "b": b, "t": 0.5, "keep": True}).json()
    assert kept["id"] in {x["id"] for x in client.get("/api/results").json()["results"]}
    zm = np.array(client.get(f"/api/results/{kept['id']}").json()["latent"])
    assert abs(np.linalg.norm(zm) - np.sqrt(50)) < 1e-3  # slerp stays on the sphere


@pytest.mark.parametrize("t", [-0.1, 1.5, "half", None])
def test_interpolate_t_validation(client, samples, t):
    assert client.post("/api/interpolate", json={"a": samples[0], "b": samples[1], "t": t}).status_code == 422


def test_interpolate_needs_latents(client, samples, uploaded):
    r = client.post("/api/interpolate", json={"a": samples[0], "b": uploaded["id"], "t": 0.5})
    assert r.status_code == 422 and "no latent" in detail(r)
    assert client.post("/api/interpolate", json={"a": "nope", "b": samples[0], "t": 0.5}).status_code == 404


def test_transition(client, samples):
    r = client.post("/api/transition", json={"a": samples[0], "b": samples[1]})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["kind"] == "transition" and d["frames"] == 30 and not d["has_latent"]
    assert d["parents"] == samples[:2]
    assert parse_bvh(client.get(f"/api/results/{d['id']}/bvh").text).num_frames == 30
    assert client.post("/api/transition", json={"a": samples[0]}).status_code == 422
    assert client.post("/api/transition", json={"a": samples[0], "b": "nope"}).status_code == 404


def test_transitions_and_timelines_made_in_the_request_are_few_at_once(client, samples):
    """Made within the request (seconds each): while every place is held, another is told to try again."""
    from dcmm.server.state import MAX_BLOCKING

    places = client.app.state.editor.blocking
    for _ in range(MAX_BLOCKING):
        assert places.acquire(blocking=False)
    try:
        for path, body in (("/api/transition", {"a": samples[0], "b": samples[1]}),
                           ("/api/compose", {"segments": samples[:2], "via": "paper"})):
            r = client.post(path, json=body)
            assert r.status_code == 429 and "try again" in detail(r), (path, r.text)
    finally:
        for _ in range(MAX_BLOCKING):
            places.release()
    assert client.post("/api/compose", json={"segments": samples[:2], "via": "paper"}).status_code == 200


def test_compose(client, samples):
    r = client.post("/api/compose", json={"segments": samples})
    assert r.status_code == 200, r.text
    plain = r.json()
    held = client.post("/api/compose", json={"segments": samples, "hold": True}).json()
    some = client.post("/api/compose", json={"segments": samples, "hold": [True, False, False]}).json()
    assert plain["kind"] == "compose" and plain["frames"] < some["frames"] < held["frames"]
    assert parse_bvh(client.get(f"/api/results/{held['id']}/bvh").text).num_frames == held["frames"]
    one = client.post("/api/compose", json={"segments": samples[:1]}).json()
    assert one["frames"] == 30


@pytest.mark.parametrize("body, code", [
    ({"segments": []}, 422), ({"segments": ["x"] * 17}, 422), ({"segments": ["nope"]}, 404),
    ({"segments": None}, 422), ({"segments": ["SAMPLE"], "hold": [True, False]}, 422),
    ({"segments": ["SAMPLE"], "overlap": -1}, 422),
])
def test_compose_validation(client, samples, body, code):
    body = dict(body)
    if body.get("segments"):
        body["segments"] = [samples[0] if s == "SAMPLE" else s for s in body["segments"]]
    assert client.post("/api/compose", json=body).status_code == code


def test_compose_needs_latents(client, samples, uploaded):
    r = client.post("/api/compose", json={"segments": [samples[0], uploaded["id"]]})
    assert r.status_code == 422 and "no latent" in detail(r)


def test_cleanup(client, app, samples, uploaded):
    for src in (samples[0], uploaded["id"]):
        r = client.post(f"/api/results/{src}/cleanup")
        assert r.status_code == 200, r.text
        d = r.json()
        assert d["kind"] == "cleanup" and d["parents"] == [src] and not d["has_latent"]
        m = parse_bvh(client.get(f"/api/results/{d['id']}/bvh").text)
        assert m.num_frames == d["frames"]
    assert client.post("/api/results/nope/cleanup").status_code == 404


# ---------------------------------------------------------------- CLI


def test_cli_serve_parser():
    from dcmm.cli import build_parser

    a = build_parser().parse_args(["serve"])
    assert (a.host, a.port, a.model, a.data) == ("127.0.0.1", 8000, None, None)
    a = build_parser().parse_args(["serve", "--host", "0.0.0.0", "--port", "9001", "--data", "d.zip"])
    assert (a.host, a.port, a.data) == ("0.0.0.0", 9001, "d.zip")


# ---------------------------------------------------------------- schemathesis: no 5xx for any input


import schemathesis  # noqa: E402  (a declared test dependency: a missing one fails, it does not skip)
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402


def _fuzz_app():
    """The app under fuzzing: built at import (schemathesis reads its OpenAPI document eagerly; its
    fixture-based lazy loader does not run under pytest 9), with a small data root of its own."""
    root = tempfile.mkdtemp(prefix="dcmm-fuzz-")
    atexit.register(shutil.rmtree, root, True)
    m = _shared_model()
    Path(root, "a.bvh").write_text(model_bvh(m, 1))
    Path(root, "bad.bvh").write_text("HIERARCHY\n")
    fuzz = create_app(model=m, data_root=root, max_iter_limit=20, job_time_limit_s=2.0, token=FUZZ_TOKEN)
    with authed(fuzz) as c:  # a few stored items, so some requests reach deeper code
        c.post("/api/sample", json={"n": 2, "seed": 0})
    return fuzz


FUZZ_TOKEN = "fuzz-token"
schema = schemathesis.openapi.from_asgi("/openapi.json", _fuzz_app())


@schema.parametrize()
@settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck))
def test_api_fuzz_no_server_errors(case):
    case.call_and_validate(checks=[not_a_server_error], headers={"X-DCMM-Token": FUZZ_TOKEN})


def test_keypose_results_meet_their_keys_exactly(client, model):
    """A key from an uploaded clip, edited by 40 degrees on two joints, holds in the result's BVH at
    30 fps and after clean-up; exact=false gives the generator's result as it is."""
    from scipy.spatial.transform import Rotation

    from dcmm.kinematics import local_to_values, motion_to_local, rotation_angle_deg

    spec = model.spec
    src = parse_bvh(model_bvh(model, 6))
    lrot, lpos = motion_to_local(src)
    for name, axis in (("Spine", [1.0, 0, 0]), ("UpperArm_R", [0, 0, 1.0])):
        j = src.skeleton.index(name)
        lrot[37, j] = (Rotation.from_rotvec(np.radians(40.0) * np.array(axis)) * Rotation.from_quat(lrot[37, j])).as_quat()
    src.values = local_to_values(src.skeleton, lrot, lpos)
    clip = client.post("/api/clips", files={"file": ("edited.bvh", format_bvh(src), "text/plain")}).json()
    errors = {}
    for exact in (True, False):
        job = client.post("/api/keypose", json={"keys": [{"clip_id": clip["id"], "frame": 37}], "exact": exact,
                                                "method": "fast", **FAST}).json()
        s = wait_job(client, job["id"])
        res = client.get(f"/api/results/{s['result_id']}").json()
        f = res["key_frames"][0]
        for what, text in (("30 fps", client.get(f"/api/results/{res['id']}/bvh", params={"fps": 30}).text),
                           ("clean", None)):
            if text is None:
                cleaned = client.post(f"/api/results/{res['id']}/cleanup").json()
                text, frame = client.get(f"/api/results/{cleaned['id']}/bvh").text, f
            else:
                frame = 3 * f
            out = motion_to_local(parse_bvh(text))[0]
            errors[exact, what] = float(rotation_angle_deg(out[frame, spec.joints], lrot[37, spec.joints]).max())
        if exact:
            assert res["meta"]["warp"]["keys"][0]["error_before_deg"] > 0.1
    assert errors[True, "30 fps"] < 0.01 and errors[True, "clean"] < 0.01
    assert errors[False, "30 fps"] > 1.0


def test_a_clip_of_the_models_joints_in_another_channel_layout_is_taken(client, model):
    """Written --rotations-only (or by Blender, three channels a joint): the model's joints, other channels.
    It was refused as "a different skeleton"; now it uploads and its frames are keys, as on the command line."""
    text = format_bvh(parse_bvh(model_bvh(model, 5)), rotations_only=True)
    r = client.post("/api/clips", files={"file": ("rot.bvh", text, "text/plain")})
    assert r.status_code == 200, r.text
    job = client.post("/api/keypose", json={"keys": [{"clip_id": r.json()["id"], "frame": 10}], "max_iter": 3}).json()
    assert wait_job(client, job["id"])["status"] == "done"
    renamed = text.replace("JOINT Spine", "JOINT Elsewhere")
    r = client.post("/api/clips", files={"file": ("renamed.bvh", renamed, "text/plain")})
    assert r.status_code == 422 and "different skeleton" in detail(r)
