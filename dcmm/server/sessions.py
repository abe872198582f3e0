"""Sessions: who may talk to the server, and each client's byte-bounded store of clips and results.

The token contract: every ``/api`` request but ``GET /api/info`` and ``GET /api/session`` carries a
session token in the ``X-DCMM-Token`` header (:data:`TOKEN_HEADER`). ``dcmm serve`` prints the
master token (scripts, the Blender add-on) and writes it to an owner-only file
(:func:`token_file`); each editor page gets one of its own from ``GET /api/session``
(:meth:`Sessions.mint`). :class:`ClientMiddleware` checks the token, the Host header and the
request's site before any body is read.

Everything a session makes lives in its :class:`Store`: uploaded or opened clips and generated
results alike are *items* (:class:`Item`) with an id. An item holds either a normalised clip ``x``
(T, D) at the model's frame rate (generated results, with the latent ``z`` where one exists) or a
BVH motion (uploaded and opened clips, foot-contact clean-ups).
"""
from __future__ import annotations

import ipaddress
import json
import os
import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated
from urllib.parse import parse_qs

import numpy as np
from fastapi import Depends, HTTPException, Request, Security
from fastapi.security import APIKeyHeader

from dcmm.errors import InputError
from dcmm.io.bvh import Motion
from dcmm.io.files import atomic_write_text
from dcmm.server.limits import send_json_error

TOKEN_HEADER = "X-DCMM-Token"
LOOPBACK_NAMES = ["localhost", "127.0.0.1", "::1"]


def new_id(prefix: str) -> str:
    """A fresh item or job id: ``prefix`` and 12 hex digits."""
    return f"{prefix}{secrets.token_hex(6)}"


# --------------------------------------------------------------------------------------------
# One session's store


@dataclass
class Item:
    id: str
    kind: str
    label: str
    x: np.ndarray | None = None  # (T, D) normalised clip at the model's rate
    motion: Motion | None = None  # a BVH motion (uploaded, opened, cleaned)
    z: np.ndarray | None = None  # (N,) latent, where the clip is G(z) (or G(z, detail))
    detail: np.ndarray | None = None  # (C, T) detail code of a detail-refined key-pose result
    key_frames: list[int] = field(default_factory=list)
    parents: list[str] = field(default_factory=list)
    meta: dict = field(default_factory=dict)
    source: str = ""
    bvh_text: str | None = None  # the item as BVH at its own rate (original text for uploads)
    warp_keys: list | None = None  # key-pose result: its keys, met exactly in its BVH (dcmm.search.warp); None: raw


def item_bytes(item: Item) -> int:
    """Memory an item holds: its arrays and its BVH text (what the store's budget counts)."""
    arrays = (item.x, item.z, item.detail, None if item.motion is None else item.motion.values)
    return sum(a.nbytes for a in arrays if a is not None) + len(item.bvh_text or "") + 1024


class Store:
    """One session's items, bounded in bytes (:func:`item_bytes`): adding an item drops the oldest
    ones until the total fits ``budget_bytes``; ``scratch`` slider previews are kept apart (the last
    ``scratch`` of them, small clips)."""

    def __init__(self, budget_bytes: int, scratch: int = 32):
        self.budget_bytes, self.scratch_capacity = int(budget_bytes), scratch
        self._items: OrderedDict[str, Item] = OrderedDict()
        self._sizes: dict[str, int] = {}
        self._scratch: OrderedDict[str, Item] = OrderedDict()
        self._lock = threading.Lock()

    @property
    def used_bytes(self) -> int:
        with self._lock:
            return sum(self._sizes.values())

    def add(self, item: Item, scratch: bool = False) -> Item:
        size = item_bytes(item)
        if size > self.budget_bytes:
            raise HTTPException(413, f"{item.label}: this item needs {size} bytes, more than a session's "
                                     f"store holds ({self.budget_bytes} bytes)")
        with self._lock:
            if scratch:
                self._scratch[item.id] = item
                while len(self._scratch) > self.scratch_capacity:
                    self._scratch.popitem(last=False)
                return item
            self._items[item.id], self._sizes[item.id] = item, size
            self._evict()
        return item

    def resized(self, item: Item) -> None:
        """Count an item again after it grew (its BVH text was cached)."""
        with self._lock:
            if item.id in self._sizes:
                self._sizes[item.id] = item_bytes(item)
                self._evict(keep=item.id)

    def _evict(self, keep: str | None = None) -> None:
        total = sum(self._sizes.values())
        for old in list(self._items):
            if total <= self.budget_bytes:
                break
            if old == keep:
                continue
            total -= self._sizes.pop(old)
            del self._items[old]

    def get(self, item_id: str) -> Item:
        with self._lock:
            item = self._items.get(item_id) or self._scratch.get(item_id)
        if item is None:
            raise HTTPException(404, f"no clip or result with id {item_id!r} in this session (unknown, or "
                                     f"dropped from its store, which keeps the newest {self.budget_bytes} bytes)")
        return item

    def list(self) -> list[Item]:
        with self._lock:
            return list(self._items.values())


# --------------------------------------------------------------------------------------------
# Sessions and their tokens


@dataclass
class Session:
    """What one client token owns: its store of clips and results (jobs name their session)."""

    token: str
    store: Store
    last_used: float = field(default_factory=time.monotonic)


class Sessions:
    """The server's client tokens. ``master`` is printed at start (scripts, the Blender add-on);
    :meth:`mint` makes one per editor page (``GET /api/session``), at most ``max_sessions`` of them,
    the least recently used dropped first. Each session has a store of ``store_bytes``."""

    def __init__(self, master_token: str, store_bytes: int, max_sessions: int):
        self.store_bytes, self.max_sessions = store_bytes, max(1, max_sessions)
        self.master = Session(master_token, Store(store_bytes))
        self._minted: OrderedDict[str, Session] = OrderedDict()
        self._lock = threading.Lock()

    def mint(self) -> Session:
        session = Session(secrets.token_urlsafe(24), Store(self.store_bytes))
        with self._lock:
            self._minted[session.token] = session
            while len(self._minted) > self.max_sessions:
                self._minted.popitem(last=False)
        return session

    def find(self, token: str | None) -> Session | None:
        if not token:
            return None
        if secrets.compare_digest(token.encode(), self.master.token.encode()):
            return self.master
        with self._lock:
            session = self._minted.get(token)
            if session is not None:
                self._minted.move_to_end(token)
                session.last_used = time.monotonic()
        return session


def host_of(value: str) -> str:
    """The host name of a Host header or URL authority, lower case, without port or IPv6 brackets."""
    value = value.strip().lower()
    if value.startswith("["):  # [::1]:8000
        return value[1:value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


class ClientMiddleware:
    """Who may talk to the server.

    - Host allow-list (``allowed_hosts``, against DNS rebinding): other Host headers get 400.
    - A browser request from another site (``Origin`` not this host, or ``Sec-Fetch-Site:
      cross-site``) gets 403 on every ``/api`` path: a page the user visits cannot drive the server.
    - Every ``/api`` request but the public ones (``GET /api/info``, ``GET /api/session``) carries
      the header ``X-DCMM-Token`` with a session token (``token`` query parameter for a BVH download
      link); without a known one it gets 401 before its body is read. The session is put in
      ``scope["state"]["session"]`` for the handlers.
    """

    PUBLIC = {("GET", "/api/info"), ("GET", "/api/session")}

    def __init__(self, app, sessions: Sessions, allowed_hosts: list[str] | None):
        self.app, self.sessions = app, sessions
        self.allowed = {host_of(h) for h in allowed_hosts} if allowed_hosts else None

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers") or []}
        host = headers.get("host", "")
        if self.allowed is not None and host_of(host) not in self.allowed:
            return await send_json_error(send, 400, "invalid host header")
        path, method = scope["path"], scope["method"]
        if not path.startswith("/api/"):
            return await self.app(scope, receive, send)
        origin = headers.get("origin")
        if headers.get("sec-fetch-site") == "cross-site" or (
                origin is not None and host_of(origin.partition("://")[2]) != host_of(host)):
            return await send_json_error(send, 403, "cross-site requests are refused: use the editor page this "
                                                    "server serves, or a script with the token")
        if (method, path) not in self.PUBLIC:
            token = headers.get(TOKEN_HEADER.lower())
            if token is None and method == "GET" and path.endswith("/bvh"):
                token = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [None])[0]
            session = self.sessions.find(token)
            if session is None:
                return await send_json_error(send, 401, f"missing or unknown {TOKEN_HEADER} header: the editor "
                                                        "page gets a token from GET /api/session; scripts use the "
                                                        "token `dcmm serve` prints (and writes to its token file)")
            scope.setdefault("state", {})["session"] = session
        await self.app(scope, receive, send)


_api_token = APIKeyHeader(name=TOKEN_HEADER, auto_error=False, scheme_name="token",
                          description="a session token: from GET /api/session (the editor page) or the master "
                                      "token `dcmm serve` prints and writes to ~/.config/dcmm/server-PORT.json "
                                      "(server-ADDRESS-PORT.json on an address other than 127.0.0.1)")


def current_session(request: Request, _token: str | None = Security(_api_token)) -> Session:
    """The caller's session (:class:`ClientMiddleware` checked the token before the body was read)."""
    session = request.scope.get("state", {}).get("session")
    if session is None:
        raise HTTPException(401, f"missing or unknown {TOKEN_HEADER} header")
    return session


Sess = Annotated[Session, Depends(current_session)]


# --------------------------------------------------------------------------------------------
# Listening address and the token file of ``dcmm serve``


def serve_hosts(host: str, allow: list[str] | None = None) -> tuple[list[str], bool]:
    """(Host headers to accept, loopback?) for a server listening on ``host``; the first is the host of
    the URL ``dcmm serve`` prints.

    Loopback: that address and the loopback names (``::1`` too, so a browser at ``http://[::1]:8000/`` is
    accepted; ``127.0.0.2`` is its own). Another address: that address plus the names in ``allow`` (what
    clients type in the address bar). A wildcard address (0.0.0.0, ::) has no name of its own, so
    ``allow`` must name one; the machine itself reaches it at the loopback names too."""
    if not host.strip():  # the socket would take it for every address, the Host check for a name
        raise InputError("--host is empty: give the address to listen on (127.0.0.1, the default; 0.0.0.0 for every "
                         "address, with --allow-host)")
    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        ip = None
    allow = list(allow or [])
    if host == "localhost" or (ip is not None and ip.is_loopback):
        return list(dict.fromkeys([host.strip("[]"), *LOOPBACK_NAMES, *allow])), True
    if ip is not None and ip.is_unspecified:
        if not allow:
            raise InputError(f"--host {host} listens on every address: name the host names clients will use with "
                             "--allow-host NAME (the Host header is checked against them, against DNS rebinding)")
        return list(dict.fromkeys([*allow, *LOOPBACK_NAMES])), False
    return list(dict.fromkeys([host, *allow])), False


def token_file(address: str, port: int) -> Path:
    """Where ``dcmm serve`` writes its URL and token for scripts (``$XDG_CONFIG_HOME`` for ``~/.config``),
    named by the numeric address the server is bound to (its socket's, so ``127.1`` is 127.0.0.1):
    ``~/.config/dcmm/server-PORT.json`` on 127.0.0.1 or every address (``0.0.0.0``, ``::``: 127.0.0.1
    reaches them too), ``server-ADDRESS-PORT.json`` on any other (``:`` written ``_``), so that two servers
    on one port (127.0.0.1 and ::1) keep a file each. The Blender add-on looks them up the same way
    (``dcmm_blender.client.token_files``). Only a number reaches the name: no path can be spelt with it."""
    ip = ipaddress.ip_address(address.split("%")[0])  # an IPv6 zone (%eth0) names no other address
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config") / "dcmm"
    if ip.is_unspecified or ip == ipaddress.ip_address("127.0.0.1"):
        return base / f"server-{port}.json"
    return base / f"server-{ip.compressed.replace(':', '_')}-{port}.json"


def write_token_file(path: Path, url: str, token: str) -> Path:
    """Write ``{"url", "header", "token"}`` to ``path``, atomically and owner-only (0600 from creation on;
    a folder it creates is 0700): a script reading it meanwhile sees the old file or the new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    atomic_write_text(path, json.dumps({"url": url, "header": TOKEN_HEADER, "token": token}), mode=0o600)
    return path
