"""Hostile input (issue 14): each finding of the probe is a regression test here.

1. limits on what a file may ask for (frame time in the parser; clip length, export frames and
   export fps in the server; a failed item is never stored);
2. NaN / Infinity in any JSON body: 422 naming the field, never the value; the connection lives on;
3. chunked bodies counted byte by byte: 413 as soon as the limit is passed;
4. the client contract: token header, same-origin sessions, per-session stores, Host allow-list;
5. CLI user errors: one line naming the argument or file, non-zero exit, no traceback;
plus the server's RSS bound under the frame-time and chunked-body cases (a server in a subprocess).
"""
from __future__ import annotations

import http.client
import json
import math
import os
import re
import socket
import stat
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

pytest.importorskip("fastapi")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient  # noqa: E402

from dcmm.io.bvh import MAX_FRAME_TIME, MIN_FRAME_TIME, BVHError, parse_bvh  # noqa: E402
from dcmm.server.app import MAX_CLIP_SECONDS, MAX_EXPORT_FRAMES, create_app, serve_hosts, write_token_file  # noqa: E402,E501
from tests.livesrv import live_server  # noqa: E402
from tests.test_server import _shared_model, authed, model_bvh  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")
ROOT = Path(__file__).resolve().parents[1]


def with_frame_time(text: str, ft: str, frames: int | None = None) -> str:
    """``text`` with another 'Frame Time:' (and, if given, only its first ``frames`` frames)."""
    lines = text.splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("Frame Time:"))
    body = lines[k + 1:] if frames is None else lines[k + 1:k + 1 + frames]
    head = lines[:k - 1] + [f"Frames: {len(body)}", f"Frame Time: {ft}"]
    return "\n".join(head + body) + "\n"


@pytest.fixture(scope="module")
def model():
    return _shared_model()


@pytest.fixture(scope="module")
def bvh30(model):
    return model_bvh(model, 5)  # the model's skeleton at 30 fps, 88 frames


@pytest.fixture(scope="module")
def client(model):
    with authed(create_app(model=model)) as c:
        yield c


def upload(c, text: str, name: str = "clip.bvh", **kw):
    return c.post("/api/clips", files={"file": (name, text, "text/plain")}, **kw)


# ---------------------------------------------------------------- 1. limits


@pytest.mark.parametrize("ft", ["5e-324", "1e-300", "9e-5", "10.5", "1000", "1e300"])
def test_parser_refuses_absurd_frame_times(bvh30, ft):
    with pytest.raises(BVHError) as e:
        parse_bvh(with_frame_time(bvh30, ft), "odd.bvh")
    line = with_frame_time(bvh30, ft).splitlines().index(f"Frame Time: {ft}") + 1
    assert e.value.source == "odd.bvh" and e.value.line == line
    assert "Frame Time" in str(e.value) and ft in str(e.value)


@pytest.mark.parametrize("ft", [MIN_FRAME_TIME, MAX_FRAME_TIME])
def test_parser_accepts_the_stated_range(bvh30, ft):
    assert parse_bvh(with_frame_time(bvh30, repr(ft)), "edge.bvh").frame_time == ft


def test_upload_over_the_clip_length_is_refused_and_not_stored(client, bvh30):
    before = client.get("/api/results").json()["results"]
    frames = math.floor(MAX_CLIP_SECONDS / MAX_FRAME_TIME) + 1  # one frame over the limit
    r = upload(client, with_frame_time(bvh30, repr(MAX_FRAME_TIME), frames), "long.bvh")
    assert r.status_code == 422 and "long.bvh" in r.json()["detail"] and "limit" in r.json()["detail"]
    for ft in ("5e-324", "1000"):
        r = upload(client, with_frame_time(bvh30, ft, 30), f"ft{ft}.bvh")
        assert r.status_code == 422 and "Frame Time" in r.json()["detail"]
    after = client.get("/api/results")
    assert after.status_code == 200 and after.json()["results"] == before


def test_export_frames_are_bounded_before_resampling(client, bvh30):
    r = upload(client, with_frame_time(bvh30, "10", 30), "slow.bvh")  # 300 s: allowed
    assert r.status_code == 200, r.text
    cid = r.json()["id"]
    over = math.floor(MAX_EXPORT_FRAMES / 300) + 1  # fps whose export is over the frame limit
    r = client.get(f"/api/results/{cid}/bvh", params={"fps": over})
    assert r.status_code == 422 and f"fps <= {over - 1}" in r.json()["detail"]
    r = client.get(f"/api/results/{cid}/bvh", params={"fps": 2})
    assert r.status_code == 200 and parse_bvh(r.text).num_frames == (30 - 1) * 10 * 2 + 1  # 290 s at 2 fps
    assert client.get("/api/results").status_code == 200


@pytest.mark.parametrize("fps", [0.5, 0, -30, 241, 1e5, "inf", "nan"])
def test_export_fps_range(client, fps):
    sid = client.post("/api/sample", json={"n": 1}).json()["results"][0]["id"]
    r = client.get(f"/api/results/{sid}/bvh", params={"fps": fps})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "fps"]


# ---------------------------------------------------------------- 2. NaN / Infinity in bodies

NON_FINITE = ["NaN", "Infinity", "-Infinity"]
BODIES = {  # a plausible body per endpoint; the test puts a non-finite number into it somewhere
    "/api/sample": {"n": 2, "seed": 0},
    "/api/keypose": {"keys": [{"clip_id": "c1", "frame": 0, "target_frame": 3}], "max_iter": 5, "sigma": 1.0,
                     "tol": 0.01, "prior": 0.001, "detail_weight": 1.0},
    "/api/interpolate": {"a": "r1", "b": "r2", "t": 0.5},
    "/api/transition": {"a": "r1", "b": "r2"},
    "/api/compose": {"segments": ["r1", "r2"], "hold": [True, False], "overlap": 4},
    "/api/data/open": {"path": "a.bvh"},
}


def _paths(value, prefix=()):
    """Every place in a JSON value where another value could go: (path, is_new_key)."""
    yield prefix, False
    if isinstance(value, dict):
        yield prefix + ("extra",), True
        for k, v in value.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, prefix + (i,))


def _with_marker(body, path):
    """``body`` as JSON text with the value at ``path`` replaced by the marker ``__X__``."""
    if not path:
        return "__X__"
    body = json.loads(json.dumps(body))
    node = body
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = "__X__"
    return json.dumps(body)


_ECHO = re.compile(r"\b(nan|inf|infinity)\b", re.I)


@given(endpoint=st.sampled_from(sorted(BODIES)), data=st.data(), bad=st.sampled_from(NON_FINITE))
@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
def test_non_finite_numbers_in_any_body_are_422(client, endpoint, data, bad):
    body = BODIES[endpoint]
    path, _ = data.draw(st.sampled_from([p for p in _paths(body) if p[0]]))
    text = _with_marker(body, path).replace('"__X__"', bad)
    r = client.post(endpoint, content=text, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, (endpoint, text, r.text)
    detail = json.loads(r.text, parse_constant=lambda c: pytest.fail(f"{c} in the response"))["detail"]
    assert isinstance(detail, list) and detail
    assert all(set(d) == {"loc", "msg", "type"} for d in detail)  # no "input", no "ctx"
    assert not _ECHO.search(r.text), r.text
    named = [d["loc"] for d in detail]  # ["body", field, ...] (a union adds its member's name)
    assert any(loc[0] == "body" and loc[1:2] == [path[0]] for loc in named), (path, named)


def test_connection_survives_a_non_finite_body(model):
    app = create_app(model=model)
    with live_server(app) as url:
        host, port = url.removeprefix("http://").split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=30)
        headers = {"Content-Type": "application/json", "X-DCMM-Token": app.state.token}
        for i in range(10):
            conn.request("POST", "/api/sample", body='{"n": NaN}', headers=headers)
            r = conn.getresponse()
            assert r.status == 422 and b"finite" in r.read()
            sock = conn.sock
            conn.request("GET", "/api/info")
            r = conn.getresponse()
            assert r.status == 200 and json.loads(r.read())["latent_dim"] > 0
            assert conn.sock is sock  # the same connection answered both
        conn.close()


# ---------------------------------------------------------------- 3. chunked bodies


def _chunks(total: int, first: bytes = b"", size: int = 1 << 16):
    yield first
    piece = b"1" * size
    for _ in range(total // size):
        yield piece


@pytest.mark.parametrize("path,first", [
    ("/api/sample", b'{"n": 1, "pad": "'),
    ("/api/clips", b'--XX\r\nContent-Disposition: form-data; name="file"; filename="a.bvh"\r\n\r\n'),
])
def test_chunked_body_over_the_limit_is_413(client, path, first):
    sent = []

    def body():
        for piece in _chunks(40 << 20, first):
            sent.append(len(piece))
            yield piece

    ctype = "application/json" if path == "/api/sample" else "multipart/form-data; boundary=XX"
    r = client.post(path, content=body(), headers={"Content-Type": ctype})
    assert r.status_code == 413 and "limit" in r.json()["detail"]
    assert client.get("/api/results").status_code == 200


def test_chunked_body_under_the_limit_is_read(client):
    r = client.post("/api/sample", content=iter([b'{"n": 1,', b' "seed": 2}']),
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 200 and len(r.json()["results"]) == 1


# ---------------------------------------------------------------- 4. the client contract


def test_requests_without_a_token_are_refused(model, bvh30):
    app = create_app(model=model)
    with TestClient(app) as c:
        assert c.get("/api/info").status_code == 200  # public
        assert upload(c, bvh30).status_code == 401
        assert c.post("/api/sample", json={"n": 1}).status_code == 401
        assert c.get("/api/results").status_code == 401
        assert c.post("/api/sample", json={"n": 1}, headers={"X-DCMM-Token": "guess"}).status_code == 401
        assert c.post("/api/sample", json={"n": 1}, headers={"X-DCMM-Token": app.state.token}).status_code == 200


def test_cross_site_requests_are_refused(model, bvh30):
    app = create_app(model=model)
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        evil = {"Origin": "http://evil.example"}
        assert upload(c, bvh30, headers=evil | {"X-DCMM-Token": app.state.token}).status_code == 403
        assert c.get("/api/session", headers=evil).status_code == 403
        assert c.get("/api/session", headers={"Sec-Fetch-Site": "cross-site"}).status_code == 403
        assert c.get("/api/session", headers={"Sec-Fetch-Site": "same-site"}).status_code == 403
        own = {"Origin": "http://127.0.0.1:8000", "Sec-Fetch-Site": "same-origin"}
        r = c.get("/api/session", headers=own | {"X-DCMM-Token": app.state.token})
        assert r.status_code == 200 and r.headers["cache-control"] == "no-store"
        assert upload(c, bvh30, headers=own | {"X-DCMM-Token": r.json()["token"]}).status_code == 200


def test_sessions_have_stores_and_jobs_of_their_own(model):
    app = create_app(model=model)
    with TestClient(app) as c:
        master = {"X-DCMM-Token": app.state.token}
        a, b = ({"X-DCMM-Token": c.get("/api/session", headers=master).json()["token"]} for _ in range(2))
        ids = [x["id"] for x in c.post("/api/sample", json={"n": 64}, headers=b).json()["results"]]
        mine = c.post("/api/sample", json={"n": 1}, headers=a).json()["results"][0]["id"]
        assert [x["id"] for x in c.get("/api/results", headers=a).json()["results"]] == [mine]
        assert c.get(f"/api/results/{ids[0]}", headers=a).status_code == 404
        assert c.get(f"/api/results/{mine}/bvh", headers=b).status_code == 404
        job = c.post("/api/keypose", json={"keys": [{"clip_id": mine, "frame": 0}], "max_iter": 2}, headers=a).json()
        assert c.get(f"/api/jobs/{job['id']}", headers=b).status_code == 404
        assert c.post(f"/api/jobs/{job['id']}/cancel", headers=b).status_code == 404
        assert c.get(f"/api/jobs/{job['id']}", headers=a).status_code == 200


def test_download_link_carries_the_token_in_its_query(client):
    sid = client.post("/api/sample", json={"n": 1}).json()["results"][0]["id"]
    token = client.headers["X-DCMM-Token"]
    with TestClient(client.app) as bare:
        assert bare.get(f"/api/results/{sid}/bvh", params={"token": token}).status_code == 200
        assert bare.get(f"/api/results/{sid}", params={"token": token}).status_code == 401  # links only


def test_sessions_are_given_only_for_the_master_token(model):
    """On loopback too: every user of the machine reaches a loopback port, and a request without Origin
    counts as same-origin; only the one who started the server has the master token (printed, 0600 file)."""
    app = create_app(model=model)
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        r = c.get("/api/session")
        assert r.status_code == 401 and "URL `dcmm serve` printed" in r.json()["detail"]
        assert c.get("/api/session", headers={"X-DCMM-Token": "guess"}).status_code == 401
        assert c.get("/api/session", headers={"X-DCMM-Token": app.state.token}).status_code == 200


def test_network_server_gives_sessions_only_for_the_master_token(model):
    app = create_app(model=model, allowed_hosts=["studio.lan"])
    with TestClient(app, base_url="http://studio.lan:8000") as c:
        assert c.get("/api/session").status_code == 401
        assert c.get("/api/session", headers={"X-DCMM-Token": app.state.token}).status_code == 200
    with TestClient(app, base_url="http://rebound.example:8000") as c:  # DNS rebinding
        assert c.get("/api/info").status_code == 400


def test_host_lists():
    hosts, loopback = serve_hosts("::1")
    assert loopback and "::1" in hosts
    app = create_app(model=_shared_model(), allowed_hosts=hosts)
    with TestClient(app, base_url="http://[::1]:8000") as c:
        assert c.get("/api/info").status_code == 200
    with TestClient(app, base_url="http://evil.example:8000") as c:
        assert c.get("/api/info").status_code == 400
    assert serve_hosts("192.168.1.5") == (["192.168.1.5"], False)
    assert serve_hosts("0.0.0.0", ["studio.lan"]) == (["studio.lan", "localhost", "127.0.0.1", "::1"], False)
    assert serve_hosts("127.0.0.2") == (["127.0.0.2", "localhost", "127.0.0.1", "::1"], True)
    assert serve_hosts("localhost")[0] == ["localhost", "127.0.0.1", "::1"]
    with pytest.raises(ValueError, match="--allow-host"):
        serve_hosts("0.0.0.0")
    for empty in ("", " "):
        with pytest.raises(ValueError, match="--host is empty"):
            serve_hosts(empty, ["studio.lan"])


def test_token_file_is_owner_only(tmp_path):
    path = tmp_path / "cfg" / "dcmm" / "server-8000.json"
    path.parent.mkdir(parents=True)
    path.write_text("old")
    os.chmod(path, 0o644)
    write_token_file(path, "http://127.0.0.1:8000/", "tok")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert [p.name for p in path.parent.iterdir()] == ["server-8000.json"]  # renamed into place: no temporary left
    assert json.loads(path.read_text()) == {"url": "http://127.0.0.1:8000/", "header": "X-DCMM-Token", "token": "tok"}


def test_openapi_documents_the_token(client):
    doc = client.get("/openapi.json").json()
    assert doc["components"]["securitySchemes"]["token"] == {
        "type": "apiKey", "in": "header", "name": "X-DCMM-Token",
        "description": doc["components"]["securitySchemes"]["token"]["description"]}
    assert "/api/session" in doc["paths"]


# ---------------------------------------------------------------- RSS of a server under attack


def _rss_mb(pid: int) -> tuple[float, float]:
    status = Path(f"/proc/{pid}/status").read_text()
    kb = dict(re.findall(r"^(VmRSS|VmHWM):\s+(\d+) kB", status, re.M))
    return int(kb["VmRSS"]) / 1024, int(kb["VmHWM"]) / 1024


def _chunked_raw(port: int, path: str, headers: dict, total: int, first: bytes = b"") -> int:
    """POST a chunked body of up to ``total`` bytes on a raw socket, stopping when the server answers;
    the status (-1: closed without one)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=60)
    head = f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nTransfer-Encoding: chunked\r\n"
    s.sendall((head + "".join(f"{k}: {v}\r\n" for k, v in headers.items()) + "\r\n").encode())
    reply = b""
    try:
        for piece in _chunks(total, first):
            s.sendall(f"{len(piece):x}\r\n".encode() + piece + b"\r\n")
            s.setblocking(False)
            try:
                reply = s.recv(65536)
            except BlockingIOError:
                pass
            s.setblocking(True)
            if reply:
                break
        s.settimeout(60)
        while b"\r\n" not in reply:
            more = s.recv(65536)
            if not more:
                break
            reply += more
    except (BrokenPipeError, ConnectionResetError):
        pass
    finally:
        s.close()
    m = re.match(rb"HTTP/1\.1 (\d+)", reply)
    return int(m.group(1)) if m else -1


RSS_BOUND_MB = 100  # the attacks below may raise the server's peak RSS by at most this much


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads RSS from /proc (Linux)")
def test_server_rss_stays_bounded_under_frame_time_and_chunked_attacks(bvh30, tmp_path):
    import httpx

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = ("import uvicorn; from dcmm.server.app import create_app; "
            f"uvicorn.run(create_app(token='t'), host='127.0.0.1', port={port}, log_level='warning')")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=os.environ | {"OMP_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120, headers={"X-DCMM-Token": "t"})
        t0 = time.monotonic()
        while True:
            assert proc.poll() is None, "server exited"
            try:
                if http.get("/api/info").status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
            assert time.monotonic() - t0 < 300, "server did not start"
        # warm up what every request uses (a sample, its export at 240 fps, a small upload)
        sid = http.post("/api/sample", json={"n": 1}).json()["results"][0]["id"]
        assert http.get(f"/api/results/{sid}/bvh", params={"fps": 240}).status_code == 200
        assert upload(http, with_frame_time(bvh30, "0.1", 30)).status_code == 200
        _, base_peak = _rss_mb(proc.pid)

        for ft in ("1000", "100", "5e-324"):
            assert upload(http, with_frame_time(bvh30, ft, 30)).status_code == 422
        cid = upload(http, with_frame_time(bvh30, "10", 30)).json()["id"]  # 300 s, allowed
        assert http.get(f"/api/results/{cid}/bvh", params={"fps": 240}).status_code == 422
        assert http.post("/api/keypose", json={"keys": [{"clip_id": cid, "frame": 29}], "max_iter": 1}).status_code == 202
        json_hdr = {"Content-Type": "application/json", "X-DCMM-Token": "t"}
        assert _chunked_raw(port, "/api/sample", json_hdr, 200 << 20, b'{"n": 1, "pad": "') == 413
        mp_hdr = {"Content-Type": "multipart/form-data; boundary=XX", "X-DCMM-Token": "t"}
        head = b'--XX\r\nContent-Disposition: form-data; name="file"; filename="big.bvh"\r\n\r\n'
        assert _chunked_raw(port, "/api/clips", mp_hdr, 200 << 20, head) == 413
        assert http.get("/api/results").status_code == 200
        _, peak = _rss_mb(proc.pid)
        assert peak - base_peak < RSS_BOUND_MB, (base_peak, peak)
    finally:
        proc.terminate()
        proc.wait(30)


# ---------------------------------------------------------------- 5. CLI user errors

from dcmm import cli  # noqa: E402
from dcmm.errors import DCMMError  # noqa: E402
from dcmm.search import parse_key, parse_position_key, read_timeline  # noqa: E402

BAD_NUMBERS = st.sampled_from(["nan", "inf", "-inf", "-1", "0", "-30", "1e999", "x", "", "1e5", "100000"])
NUMERIC_FLAGS = ["--popsize", "--sigma", "--max-iter", "--tol", "--restarts", "--refine", "--screen", "--grad-steps",
                 "--detail-steps", "--detail-weight", "--detail-accel", "--prior", "--patience", "--fps"]


def _dest(command: str, flag: str) -> str:
    """The attribute a flag of ``command`` sets (an older spelling such as --refine sets refine_steps)."""
    import argparse

    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    return next(a.dest for a in sub._actions if flag in a.option_strings)


@given(flag=st.sampled_from(NUMERIC_FLAGS), value=BAD_NUMBERS, command=st.sampled_from(["keypose", "compose"]))
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_argument_parser_turns_bad_numbers_into_usage_errors(flag, value, command, capsys):
    argv = [command] + (["t.json"] if command == "compose" else []) + ["--out", "o.bvh", f"{flag}={value}"]
    try:
        a = cli.build_parser().parse_args(argv)
    except SystemExit as e:  # argparse: one "error: argument --flag: ..." line and exit 2
        err = capsys.readouterr().err  # argparse names an option by all its spellings: --gradient-steps/--grad-steps
        assert e.code == 2 and re.search(rf"argument (\S+/)?{re.escape(flag)}[/:]", err), err
        return
    v = getattr(a, _dest(command, flag))  # accepted: then it is a sensible value
    assert math.isfinite(v) and v >= 0 and (flag != "--fps" or 1 <= v <= 240)
    assert flag not in ("--sigma", "--max-iter", "--restarts", "--popsize") or v > 0


@given(text=st.one_of(st.text(max_size=30), st.builds(
    lambda j, f, xyz: f"{j}:{f}:{xyz}", st.sampled_from(["Hand_R", "", "x"]),
    st.sampled_from(["12", "*", "-1", "x", ""]),
    st.lists(st.sampled_from(["nan", "inf", "1", "-2.5", "", "1e999"]), max_size=4).map(",".join))))
@settings(max_examples=150, deadline=None)
def test_position_key_parser(text):
    try:
        key = parse_position_key(text)
    except DCMMError as e:
        assert "--pos" in str(e)
        return
    assert key.position.shape == (3,) and all(math.isfinite(v) for v in key.position)


JSON_VALUES = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True),
                                     st.text(max_size=5)),
                           lambda kids: st.one_of(st.lists(kids, max_size=3),
                                                  st.dictionaries(st.sampled_from(
                                                      ["segments", "latent", "keys", "hold", "joints", "mode",
                                                       "overlap", "pose", "frame"]), kids, max_size=4)),
                           max_leaves=10)


@given(value=JSON_VALUES)
@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
def test_timeline_and_pose_json_parsers(value, tmp_path_factory):
    d = tmp_path_factory.mktemp("j")
    path = d / "t.json"
    path.write_text(json.dumps(value))  # NaN and Infinity too: json.dumps writes them
    try:
        t = read_timeline(str(path))
    except DCMMError as e:
        assert str(path) in str(e)
    else:
        assert isinstance(t["segments"], list) and all(isinstance(s, dict) for s in t["segments"])
    try:
        key = parse_key(_shared_model().spec, str(path), None)
    except DCMMError as e:
        assert str(path) in str(e) or "key" in str(e)
    else:
        assert all(math.isfinite(v) for v in key.pose) and (key.frame is None or key.frame >= 0)


def _dcmm(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dcmm.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600, env=os.environ | {"OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)})


def test_cli_user_errors_are_one_line(tmp_path, bvh30):
    (tmp_path / "tiny.bvh").write_text(with_frame_time(bvh30, "5e-324"))
    (tmp_path / "list.json").write_text("[1, 2]")
    (tmp_path / "pose.json").write_text('{"pose": [0, 0], "frame": "x"}')
    cases = [
        (["keypose", "--key", "tiny.bvh:0", "--out", "o.bvh"], "tiny.bvh, line"),
        (["keypose", "--pos", "Hand_R:12:nan,0,0", "--out", "o.bvh"], "--pos"),
        (["keypose", "--key", "pose.json", "--out", "o.bvh"], "pose.json"),
        (["compose", "list.json", "--out", "o.bvh"], "list.json"),
        (["sample", "--fps", "-30", "--out", "s"], "--fps"),
    ]
    for argv, named in cases:
        r = _dcmm(*argv, cwd=tmp_path)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (argv, r.stderr)
        errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
        assert len(errors) == 1 and named in errors[0], (argv, r.stderr)
    assert not (tmp_path / "o.bvh").exists() and not (tmp_path / "s").exists()


def test_cli_bug_keeps_its_traceback(monkeypatch, capsys):
    def bug(a):
        raise KeyError("an internal bug")

    monkeypatch.setattr(cli.commands, "cmd_view", bug)
    with pytest.raises(KeyError):
        cli.main(["view", "x.bvh", "--out", "x.html"])


def test_keypose_json_report_is_strict_json(tmp_path):
    r = _dcmm("keypose", "--pos", "Hand_R:*:30,150,20", "--method", "fast", "--max-iter", "2", "--json",
              "--out", "k.bvh", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout.strip().splitlines()[-1], parse_constant=lambda c: pytest.fail(c))
    assert report["bvh"] == "k.bvh"


# ---------------------------------------------------------------- 6. smaller findings


@pytest.mark.parametrize("text, needle", [("HIERARCHY\nMOTION\n", "line 1"),
                                          ("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n", "line"),
                                          (b"HIERARCHY\n\xff\xfe ROOT", "line")])
def test_view_refuses_a_broken_file_and_names_it(tmp_path, capsys, text, needle):
    path = tmp_path / "broken.bvh"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    assert cli.main(["view", str(path), "--out", str(tmp_path / "v.html")]) == 2
    err = capsys.readouterr().err
    assert "broken.bvh" in err and needle in err and not (tmp_path / "v.html").exists()


def test_a_utf8_byte_order_mark_reads_like_the_server_reads_it(tmp_path, bvh30):
    from dcmm.io.bvh import read_bvh

    path = tmp_path / "bom.bvh"
    path.write_bytes(b"\xef\xbb\xbf" + bvh30.encode())
    assert read_bvh(path).num_frames == parse_bvh(bvh30).num_frames


def test_a_damaged_zip_member_in_the_data_root_is_422(model, tmp_path, bvh30):
    import zipfile

    archive = tmp_path / "root.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("a.bvh", bvh30)
    raw = bytearray(archive.read_bytes())
    start = raw.index(b"a.bvh") + len(b"a.bvh")  # first bytes of the compressed data after the local header
    raw[start + 20] ^= 0xFF  # flip a byte of the compressed data: the CRC (or inflate) fails on reading
    archive.write_bytes(bytes(raw))
    with authed(create_app(model=model, data_root=archive)) as c:
        r = c.post("/api/data/open", json={"path": "a.bvh"})
        assert r.status_code == 422, r.text
        assert "cannot be read" in r.text or "line" in r.text
        assert c.get("/api/results").status_code == 200


def test_sample_into_an_earlier_runs_folder_is_all_new_or_all_old(tmp_path, monkeypatch):
    from dcmm import generate

    out = tmp_path / "s"
    assert cli.main(["sample", "--n", "3", "--seed", "1", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real = generate.write_motion
    calls = [0]

    def failing(*a, **kw):
        calls[0] += 1
        if calls[0] == 2:
            raise OSError("disk full")
        return real(*a, **kw)

    monkeypatch.setattr(generate, "write_motion", failing)
    assert cli.main(["sample", "--n", "2", "--seed", "2", "--out", str(out)]) == 2  # fails at its second clip
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # the earlier run, untouched
    monkeypatch.undo()
    assert cli.main(["sample", "--n", "2", "--seed", "2", "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["index.html", "sample_000.bvh", "sample_000.latent.json", "sample_001.bvh",
                     "sample_001.latent.json"]  # the third clip of the earlier run is gone with it


def test_dry_run_resume_past_four_steps_writes_the_model_it_names(tmp_path, capsys):
    from dcmm.checkpoint import checkpoint_step
    from tests.tinydata import tiny_dataset

    ds = tiny_dataset(tmp_path)
    data = tmp_path / "ds.safetensors"
    ds.save(data)
    run = tmp_path / "run"
    small = ["--g-widths", "16", "16", "8", "8", "8", "--d-widths", "8", "8"]
    assert cli.main(["train", "--data", str(data), "--out", str(run), "--steps", "10", "--preview-every", "0",
                     *small]) == 0
    model = run / "model.safetensors"
    stamp = model.stat().st_mtime_ns
    assert cli.main(["train", "--data", str(data), "--out", str(run), "--resume", "--dry-run"]) == 0
    assert checkpoint_step(run / "checkpoint.safetensors") == 14 and model.stat().st_mtime_ns != stamp


def test_a_large_sample_writes_every_clip_and_a_page_of_the_first_ones(tmp_path, monkeypatch, capsys):
    """--n 500 made a 22 MB page (10,000 at 240 fps: 9 GB held in memory); the page plays the first
    PAGE_CLIPS, every clip is a file. --rotations-only writes the layout three.js reads."""
    import json as json_mod
    import re

    from dcmm import generate
    from dcmm.io.bvh import read_bvh

    monkeypatch.setattr(generate, "PAGE_CLIPS", 3)
    monkeypatch.setattr(cli.commands, "PAGE_CLIPS", 3)
    out = tmp_path / "s"
    assert cli.main(["sample", "--n", "5", "--out", str(out), "--rotations-only"]) == 0
    assert "wrote 5 BVH clips" in capsys.readouterr().out
    assert len(list(out.glob("sample_*.bvh"))) == 5
    page = (out / "index.html").read_text()
    clips = json_mod.loads(re.search(r'id="dcmm-clips">(.*?)</script>', page, re.S).group(1))
    assert [c["name"] for c in clips] == ["sample_000", "sample_001", "sample_002"] and "the first 3 of 5" in page
    sk = read_bvh(out / "sample_004.bvh").skeleton
    assert [len(c) for c in sk.channels].count(6) == 1  # position channels on the moving root alone
