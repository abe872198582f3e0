"""The DCMM server client of the add-on: standard library only (urllib, json), no PyTorch.

Every request but ``GET /api/info`` carries the token header; every failure becomes a
:class:`ServerError` whose message is one line for Blender's report area.
"""
from __future__ import annotations

import ipaddress
import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

TOKEN_HEADER = "X-DCMM-Token"
DEFAULT_URL = "http://127.0.0.1:8000"


class ServerError(Exception):
    """A problem talking to the server, said in one line (no server, bad token, the server's own error)."""


def token_files(url: str) -> list[Path]:
    """Where ``dcmm serve`` may have written the token of the server at ``url``, the likeliest first (as
    ``dcmm.server.sessions.token_file`` names them): ``server-ADDRESS-PORT.json`` for an address other than
    127.0.0.1, then ``server-PORT.json`` (a server on 127.0.0.1, or on every address), and for ``localhost``
    the ::1 server's too. ServerError for a URL with no valid port."""
    parts = urllib.parse.urlparse(url)
    if parts.scheme not in ("http", "https") or not parts.netloc:  # "127.0.0.1:8000" parses as scheme "127.0.0.1"
        raise ServerError(f"{url!r} is not a server URL: write http://HOST:PORT, e.g. {DEFAULT_URL}")
    try:
        port = parts.port or 80
    except ValueError:
        raise ServerError(f"{url!r} is not a server URL: write http://HOST:PORT, e.g. {DEFAULT_URL}") from None
    host = urllib.parse.unquote(parts.hostname or "127.0.0.1")
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config") / "dcmm"
    names = []
    try:
        ip = ipaddress.ip_address(host.split("%")[0])
    except ValueError:  # a host name: its server listens on 127.0.0.1 or every address, or on ::1 for localhost
        ip = None
    if ip is not None and not (ip.is_unspecified or ip == ipaddress.ip_address("127.0.0.1")):
        names.append(f"server-{ip.compressed.replace(':', '_')}-{port}.json")
    names.append(f"server-{port}.json")
    if host == "localhost":
        names.append(f"server-__1-{port}.json")
    return [base / name for name in names]


def find_token(url: str, token: str = "") -> str:
    """The token from the preferences, or else from the first token file of the server's there is."""
    if token.strip():
        return token.strip()
    paths = token_files(url)
    for path in paths:
        try:
            return str(json.loads(path.read_text())["token"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
    raise ServerError(f"no token: set it in the add-on preferences (DCMM > Token), or start `dcmm serve` on this "
                      f"machine for {url} (it writes {paths[0]})")


class Client:
    """JSON calls to one server with one token."""

    def __init__(self, url: str, token: str, timeout: float = 60.0):
        self.url, self.token, self.timeout = url.rstrip("/"), token, timeout

    def call(self, method: str, path: str, body: dict | None = None, text: bool = False):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method,
                                     headers={TOKEN_HEADER: self.token, "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                raw = r.read().decode("utf-8")
        except urllib.error.HTTPError as e:
            raise ServerError(self._http_message(e)) from None
        except (urllib.error.URLError, OSError) as e:
            reason = getattr(e, "reason", e)
            raise ServerError(f"no DCMM server answers at {self.url} ({reason}): start it with `dcmm serve` or "
                              "set the address in the add-on preferences") from None
        return raw if text else json.loads(raw)

    def _http_message(self, e: urllib.error.HTTPError) -> str:
        try:
            detail = json.loads(e.read().decode("utf-8")).get("detail", "")
        except (ValueError, AttributeError, OSError):
            detail = ""
        if isinstance(detail, list):  # a validation error: where and what
            detail = "; ".join(f"{'.'.join(map(str, d.get('loc', [])))}: {d.get('msg', '')}" for d in detail[:3])
        if e.code == 401:
            return (f"the server at {self.url} refused the token (missing or wrong): copy the token `dcmm serve` "
                    "printed into the add-on preferences, or clear it to read the server's token file")
        return f"server error {e.code}: {detail or e.reason}"

    def wait_job(self, job: dict, progress=None, poll: float = 2.0) -> dict:
        """Poll a job until it ends; ``progress(job)`` after each answer. Returns the finished job."""
        while job["status"] in ("queued", "running"):
            job = self.call("GET", f"/api/jobs/{job['id']}?wait={poll}")
            if progress is not None:
                progress(job)
        if job["status"] != "done":
            raise ServerError(f"the search {job['status']}: {job.get('error') or job.get('stop_reason')}")
        return job

    def run_job(self, path: str, body: dict, progress=None) -> tuple[dict, str]:
        """Start a search job, wait for it, and fetch its result's BVH: (result summary, BVH text)."""
        job = self.wait_job(self.call("POST", path, body), progress)
        rid = job["result_id"]
        return self.call("GET", f"/api/results/{rid}"), self.call("GET", f"/api/results/{rid}/bvh", text=True)


def elapsed(t0: float) -> str:
    return f"{time.monotonic() - t0:.1f} s"
