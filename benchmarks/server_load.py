"""Load test of the editing server: many concurrent key-pose searches plus sample requests.

Starts ``dcmm serve`` on a free loopback port (its own process, one torch thread), submits
``--keypose`` key-pose searches and ``--samples`` sample requests all at once (httpx, asyncio),
long-polls every job until it ends, checks each result exists, and probes ``GET /api/info`` the whole
time (responsiveness under load). Reports errors, lost jobs, p50/p95/max latencies and writes JSON.
Bounded: it gives up after ``--timeout`` seconds (what is unfinished then counts as lost) and stops
the server whatever happens.

    python benchmarks/server_load.py [--keypose 50] [--samples 20] [--max-iter 50] [--timeout 600]
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from dcmm.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(port: int, threads: int, log) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "dcmm.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--threads", str(threads)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


async def wait_ready(client: httpx.AsyncClient, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode} (see its log above)")
        try:
            if (await client.get("/api/info")).status_code == 200:
                return
        except httpx.TransportError:
            pass
        await asyncio.sleep(0.2)
    raise RuntimeError(f"server did not answer within {timeout} s")


def pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def stats(values: list[float]) -> dict:
    return {"n": len(values), "p50": pct(values, 50), "p95": pct(values, 95),
            "max": max(values) if values else None, "mean": float(np.mean(values)) if values else None}


async def keypose_task(client, i: int, clip_ids: list[str], max_iter: int, poll: float, deadline: float) -> dict:
    keys = [{"clip_id": clip_ids[i % len(clip_ids)], "frame": (3 * i) % 30},
            {"clip_id": clip_ids[(i + 1) % len(clip_ids)], "frame": (7 * i + 11) % 30}]
    rec = {"kind": "keypose", "i": i, "ok": False}
    t0 = time.perf_counter()
    try:
        r = await client.post("/api/keypose", json={"keys": keys, "seed": i, "max_iter": max_iter, "tol": 0.0})
        rec["submit_s"] = time.perf_counter() - t0
        if r.status_code != 202:
            rec["error"] = f"submit {r.status_code}: {r.text[:200]}"
            return rec
        job_id = r.json()["id"]
        while True:
            if time.monotonic() > deadline:
                rec["error"] = "lost: not finished before the time limit"
                await client.post(f"/api/jobs/{job_id}/cancel")
                return rec
            s = (await client.get(f"/api/jobs/{job_id}", params={"wait": poll})).json()  # long poll
            if s["status"] not in ("queued", "running"):
                break
        rec["latency_s"] = time.perf_counter() - t0
        rec["run_s"], rec["iterations"], rec["status"] = s["elapsed_s"], s["iteration"], s["status"]
        if s["status"] != "done" or not s["result_id"]:
            rec["error"] = f"job ended {s['status']}: {s.get('error')}"
            return rec
        res = await client.get(f"/api/results/{s['result_id']}")
        if res.status_code != 200 or len(res.json()["key_frames"]) != 2 or s["iteration"] != max_iter:
            rec["error"] = f"bad result: {res.status_code} {res.text[:200]}"
            return rec
        rec["ok"] = True
    except httpx.HTTPError as e:
        rec["error"] = f"{type(e).__name__}: {e}"
    return rec


async def sample_task(client, i: int) -> dict:
    rec = {"kind": "sample", "i": i, "ok": False}
    t0 = time.perf_counter()
    try:
        r = await client.post("/api/sample", json={"n": 4, "seed": 1000 + i})
        rec["latency_s"] = time.perf_counter() - t0
        if r.status_code == 200 and len(r.json()["results"]) == 4:
            rec["ok"] = True
        else:
            rec["error"] = f"{r.status_code}: {r.text[:200]}"
    except httpx.HTTPError as e:
        rec["error"] = f"{type(e).__name__}: {e}"
    return rec


async def probe_info(client, stop: asyncio.Event, out: list[float], errors: list[str]) -> None:
    while not stop.is_set():
        t0 = time.perf_counter()
        try:
            r = await client.get("/api/info")
            if r.status_code == 200:
                out.append(time.perf_counter() - t0)
            else:
                errors.append(f"info {r.status_code}")
        except httpx.HTTPError as e:
            errors.append(f"info {type(e).__name__}")
        await asyncio.sleep(0.25)


async def run(a) -> dict:
    port = free_port()
    log = tempfile.TemporaryFile()
    proc = start_server(port, a.threads, log)
    limits = httpx.Limits(max_connections=a.keypose + a.samples + 8)
    try:
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=60.0, limits=limits) as client:
            await wait_ready(client, proc)
            session = (await client.get("/api/session")).json()  # a session token, as the editor page gets
            client.headers[session["header"]] = session["token"]
            clip_ids = [r["id"] for r in (await client.post("/api/sample", json={"n": 4, "seed": 0})).json()["results"]]
            stop, info_times, info_errors = asyncio.Event(), [], []
            prober = asyncio.create_task(probe_info(client, stop, info_times, info_errors))
            t0 = time.perf_counter()
            deadline = time.monotonic() + a.timeout
            tasks = [keypose_task(client, i, clip_ids, a.max_iter, a.poll, deadline) for i in range(a.keypose)]
            tasks += [sample_task(client, i) for i in range(a.samples)]
            records = await asyncio.gather(*tasks)
            wall = time.perf_counter() - t0
            stop.set()
            await prober
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.seek(0)
        tail = log.read()[-2000:].decode(errors="replace").strip()
        if tail:
            print(f"server log:\n{tail}", file=sys.stderr)
        log.close()
    kp = [r for r in records if r["kind"] == "keypose"]
    sm = [r for r in records if r["kind"] == "sample"]
    return {
        "config": {"keypose": a.keypose, "samples": a.samples, "max_iter": a.max_iter, "keys_per_job": 2,
                   "sample_n": 4, "server_threads": a.threads, "job_workers": 1, "timeout_s": a.timeout},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "wall_s": wall,
        "keypose": {"submitted": len(kp), "ok": sum(r["ok"] for r in kp),
                    "errors": [r["error"] for r in kp if not r["ok"]],
                    "lost": sum(1 for r in kp if r.get("error", "").startswith("lost")),
                    "submit_s": stats([r["submit_s"] for r in kp if "submit_s" in r]),
                    "submit_to_result_s": stats([r["latency_s"] for r in kp if r["ok"]]),
                    "server_run_s": stats([r["run_s"] for r in kp if r["ok"]]),
                    "jobs_per_s": sum(r["ok"] for r in kp) / wall},
        "sample": {"submitted": len(sm), "ok": sum(r["ok"] for r in sm),
                   "errors": [r["error"] for r in sm if not r["ok"]],
                   "latency_s": stats([r["latency_s"] for r in sm if r["ok"]])},
        "info_probe": {"errors": info_errors, "latency_s": stats(info_times)},
    }


def table(res: dict) -> str:
    def row(name, s):
        f = lambda v: "-" if v is None else f"{v * 1e3:9.1f}"  # noqa: E731
        return f"{name:<32}{s['n']:>6}{f(s['p50'])}{f(s['p95'])}{f(s['max'])}"

    k, s, i = res["keypose"], res["sample"], res["info_probe"]
    lines = [f"{'latency (ms)':<32}{'n':>6}{'p50':>9}{'p95':>9}{'max':>9}",
             row("keypose submit (POST)", k["submit_s"]),
             row("keypose submit -> result", k["submit_to_result_s"]),
             row("keypose server run time", k["server_run_s"]),
             row("sample (n=4)", s["latency_s"]),
             row("GET /api/info during load", i["latency_s"]),
             "",
             f"keypose jobs: {k['ok']}/{k['submitted']} ok, {len(k['errors'])} errors, {k['lost']} lost; "
             f"samples: {s['ok']}/{s['submitted']} ok; info probe errors: {len(i['errors'])}",
             f"wall {res['wall_s']:.1f} s, {k['jobs_per_s']:.2f} searches/s "
             f"(max_iter {res['config']['max_iter']}, one search worker, "
             f"{res['config']['server_threads']} torch thread)"]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keypose", type=int, default=50, help="concurrent key-pose searches (at most 200)")
    p.add_argument("--samples", type=int, default=20, help="concurrent sample requests (at most 200)")
    p.add_argument("--max-iter", type=int, default=50, help="CMA-ES generations per search (at most 2000)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the server")
    p.add_argument("--poll", type=float, default=5.0, help="long-poll wait of each job status request (s)")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/server_load.json"))
    a = p.parse_args()
    a.keypose, a.samples = min(max(a.keypose, 0), 200), min(max(a.samples, 0), 200)
    a.max_iter = min(max(a.max_iter, 1), 2000)
    res = asyncio.run(run(a))
    print(table(res))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res["provenance"] = provenance(seeds={"keypose": "i", "sample": "1000 + i"})
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")
    clean = (not res["keypose"]["errors"] and not res["sample"]["errors"] and not res["info_probe"]["errors"])
    return 0 if clean else 1


if __name__ == "__main__":
    sys.exit(main())
