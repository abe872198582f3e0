"""Hostile-input probe of the editing server (issue 14): status codes, seconds and server RSS.

Starts ``dcmm serve`` on a free loopback port (its own process), then sends what an attacker or a
careless user would: uploads with absurd frame times, exports at high rates, NaN in JSON bodies,
a chunked body far over the limit, a cross-origin upload. Prints a table (status, seconds, server
RSS and peak RSS after each case, from /proc) and writes JSON. Works against servers with or without
the client token (it asks ``GET /api/session`` and sends the token where there is one).

    python benchmarks/hostile.py [--chunked-mb 50] [--out benchmarks/results/hostile.json]
"""
from __future__ import annotations

import argparse
import json
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from dcmm.io.files import atomic_write_text
from dcmm.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]
MULTIPART_HEAD = (b'--XX\r\nContent-Disposition: form-data; name="file"; filename="big.bvh"\r\n'
                  b"Content-Type: text/plain\r\n\r\n")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> tuple[float, float]:
    """(current, peak) resident memory of a process in MB (Linux /proc)."""
    status = Path(f"/proc/{pid}/status").read_text()
    kb = {k: int(v) for k, v in re.findall(r"^(VmRSS|VmHWM):\s+(\d+) kB", status, re.M)}
    return kb["VmRSS"] / 1024, kb["VmHWM"] / 1024


def chunked_post(port: int, path: str, headers: dict, total_bytes: int, chunk: int = 1 << 16,
                 prefix: bytes = b"") -> tuple[int, int]:
    """POST a chunked body of ``total_bytes`` (no Content-Length) on a raw socket; stop sending as
    soon as the server answers. Returns (status or -1 if the connection closed unanswered, bytes sent)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=60)
    head = f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nTransfer-Encoding: chunked\r\n"
    head += "".join(f"{k}: {v}\r\n" for k, v in headers.items()) + "\r\n"
    s.sendall(head.encode())
    sent, piece = 0, b"[" + b"1," * (chunk // 2 - 1) + b"1"
    if prefix:
        s.sendall(f"{len(prefix):x}\r\n".encode() + prefix + b"\r\n")
    s.setblocking(False)
    reply = b""
    try:
        while sent < total_bytes:
            try:
                reply += s.recv(65536)
                if reply:
                    break
            except BlockingIOError:
                pass
            data = f"{len(piece):x}\r\n".encode() + piece + b"\r\n"
            s.setblocking(True)
            s.sendall(data)
            s.setblocking(False)
            sent += len(piece)
        s.setblocking(True)
        if not reply:
            s.sendall(b"0\r\n\r\n")
        s.settimeout(120)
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
    return (int(m.group(1)) if m else -1), sent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--chunked-mb", type=int, default=50, help="size of the chunked JSON body")
    ap.add_argument("--frame-time", type=float, default=10.0,
                    help="frame time of the long upload exported at 240 fps (the issue used 100 and 1000)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "hostile.json"))
    a = ap.parse_args()

    port = free_port()
    log = open(Path(a.out).with_suffix(".log"), "w")
    proc = subprocess.Popen([sys.executable, "-m", "dcmm.cli", "serve", "--port", str(port)], cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT)
    rows = []
    try:
        http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=600)
        t0 = time.monotonic()
        while True:
            if proc.poll() is not None:
                raise RuntimeError("server exited")
            try:
                if http.get("/api/info").status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
            if time.monotonic() - t0 > 180:
                raise RuntimeError("server did not start")
        r = http.get("/api/session")
        token = r.json()["token"] if r.status_code == 200 else None
        if token:
            http.headers["X-DCMM-Token"] = token

        def case(name: str, fn) -> httpx.Response | None:
            t = time.monotonic()
            try:
                res = fn()
                status = res.status_code if isinstance(res, httpx.Response) else res
            except httpx.HTTPError as e:
                res, status = None, f"{type(e).__name__}"
            dt = time.monotonic() - t
            alive = proc.poll() is None
            rss, peak = rss_mb(proc.pid) if alive else (float("nan"), float("nan"))
            rows.append({"case": name, "status": status, "seconds": round(dt, 3), "rss_mb": round(rss),
                         "peak_rss_mb": round(peak), "server_alive": alive})
            print(f"{name:58s} {str(status):>8s} {dt:8.2f} s  RSS {rss:7.0f} MB  peak {peak:7.0f} MB")
            return res

        case("startup", lambda: 200)
        sid = http.post("/api/sample", json={"n": 1, "seed": 0}).json()["results"][0]["id"]
        bvh = http.get(f"/api/results/{sid}/bvh").text

        def with_frame_time(ft: str) -> str:
            return re.sub(r"Frame Time: .*", f"Frame Time: {ft}", bvh)

        def upload(text: str, name: str, headers: dict | None = None) -> httpx.Response:
            return http.post("/api/clips", files={"file": (name, text, "text/plain")}, headers=headers or {})

        r = case("upload Frame Time 5e-324", lambda: upload(with_frame_time("5e-324"), "tiny.bvh"))
        if r is not None and r.status_code == 200:
            cid = r.json()["id"]
            case("  keypose on it", lambda: http.post("/api/keypose", json={"keys": [{"clip_id": cid, "frame": 0}],
                                                                          "max_iter": 2}))
            case("  its bvh", lambda: http.get(f"/api/results/{cid}/bvh"))
        case("GET /api/results afterwards", lambda: http.get("/api/results"))
        r = case("upload Frame Time 1000", lambda: upload(with_frame_time("1000"), "slow.bvh"))
        r = case(f"upload Frame Time {a.frame_time:g}", lambda: upload(with_frame_time(f"{a.frame_time:g}"), "long.bvh"))
        if r is not None and r.status_code == 200:
            cid = r.json()["id"]
            case("  its bvh at fps=240", lambda: http.get(f"/api/results/{cid}/bvh", params={"fps": 240}))
        case("GET bvh of a sample at fps=0.5", lambda: http.get(f"/api/results/{sid}/bvh", params={"fps": 0.5}))
        for body, what in (('{"n": NaN}', "sample n NaN"), ('{"n": 1, "bogus": Infinity}', "sample extra Infinity"),
                           (f'{{"a": "{sid}", "b": "{sid}", "t": NaN}}', "interpolate t NaN")):
            path = "/api/interpolate" if "interp" in what else "/api/sample"
            case(f"POST {what}", lambda: http.post(path, content=body, headers={"Content-Type": "application/json"}))
            case("  next request on the connection", lambda: http.get("/api/info"))
        hdr = {"Content-Type": "application/json"} | ({"X-DCMM-Token": token} if token else {})
        case(f"chunked JSON body, {a.chunked_mb} MB, no Content-Length",
             lambda: chunked_post(port, "/api/sample", hdr, a.chunked_mb << 20)[0])
        hdr = {"Content-Type": "multipart/form-data; boundary=XX"} | ({"X-DCMM-Token": token} if token else {})
        case(f"chunked multipart, {a.chunked_mb} MB, no Content-Length",
             lambda: chunked_post(port, "/api/clips", hdr, a.chunked_mb << 20, prefix=MULTIPART_HEAD)[0])
        evil = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
        case("cross-origin upload (Origin: http://evil.example)",
             lambda: evil.post("/api/clips", files={"file": ("x.bvh", bvh, "text/plain")},
                               headers={"Origin": "http://evil.example"}))
        case("cross-site GET /api/session (Sec-Fetch-Site: cross-site)",
             lambda: evil.get("/api/session", headers={"Origin": "http://evil.example",
                                                       "Sec-Fetch-Site": "cross-site"}))
    finally:
        proc.terminate()
        proc.wait(30)
        log.close()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(a.out, json.dumps({"token": bool(token), "rows": rows, "provenance": provenance()}, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
