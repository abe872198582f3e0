"""FastAPI app for interactive editing: sampling, key-pose search jobs, interpolation, transitions,
timelines and BVH import/export, plus the editor page (``/``).

Everything a session makes lives in a bounded in-memory store (:class:`Store`): uploaded or opened
clips and generated results alike are *items* with an id. An item holds either a normalised clip
``x`` (T, D) at the model's frame rate (generated results, with the latent ``z`` where one exists)
or a BVH motion (uploaded and opened clips, foot-contact clean-ups).

Key-pose searches run as jobs on a small thread pool of their own, never on the event loop; each
reports progress through :func:`dcmm.edit.search_keys`' callback, which is also how a job is
cancelled or stopped at its time limit. The other endpoints are plain ``def`` handlers, which
FastAPI runs in its worker threads, so one slow request never blocks the others.

Bad input gives a 4xx JSON error ``{"detail": ...}``: 404 unknown ids, 403 data paths outside the
data root, 413 oversize bodies, 422 invalid requests, malformed BVH (the :class:`BVHError`
message) and foreign skeletons (the :class:`SkeletonMismatchError` message), 429 a full job queue.
"""
from __future__ import annotations

import asyncio
import math
import os
import re
import secrets
import threading
import time
import warnings
import zipfile
import zlib
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Annotated, Literal
from urllib.parse import parse_qs

import numpy as np
from fastapi import Depends, FastAPI, File, HTTPException, Query, Request, Security, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.security import APIKeyHeader
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

from dcmm.errors import InputError
from dcmm.features import SkeletonMismatchError
from dcmm.io.bvh import BVHError, Motion, format_bvh, parse_bvh

STATIC_DIR = Path(__file__).parent / "static"
VENDOR_DIR = Path(__file__).resolve().parents[1] / "viewer" / "vendor"

MAX_UPLOAD_BYTES = 5 * 1024 * 1024  # BVH uploads
MAX_DATA_FILE_BYTES = 32 * 1024 * 1024  # clips opened from the data root
MAX_JSON_BYTES = 1024 * 1024  # any other request body
MAX_KEYS = 16
MAX_ITER = 2000
MAX_RESTARTS = 8
MAX_SAMPLES = 64
MAX_SEGMENTS = 16
MIN_EXPORT_FPS = 1.0
MAX_EXPORT_FPS = 240.0
MAX_CLIP_SECONDS = 600.0  # longest clip an upload or data-root file may last (10 minutes)
MAX_EXPORT_FRAMES = 36_000  # most frames one BVH download may have after resampling (2.5 min at 240 fps)
STORE_BYTES = 128 * 1024 * 1024  # memory budget of one session's results (arrays and BVH text)
MAX_SESSIONS = 16  # editor pages with a store of their own; the least recently used one goes first
TOKEN_HEADER = "X-DCMM-Token"
MAX_LIST = 5000  # data-root entries per listing page
SEED_MAX = 2**32 - 1
ID_RE = r"^[A-Za-z0-9_-]{1,64}$"


# --------------------------------------------------------------------------------------------
# Request and response models (they are the OpenAPI documentation)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


ItemId = Annotated[str, Field(min_length=1, max_length=64, description="clip or result id")]


class SampleRequest(_Strict):
    n: int = Field(4, ge=1, le=MAX_SAMPLES, description="number of clips")
    seed: int = Field(0, ge=0, le=SEED_MAX, description="random seed (same seed, same clips)")


class KeySpec(_Strict):
    clip_id: ItemId = Field(description="clip (uploaded/opened) or result the key pose is taken from")
    frame: int = Field(ge=0, le=10_000_000, description="frame of that clip, counted at the clip's own rate")
    target_frame: int | None = Field(None, ge=0, le=100_000,
                                     description="timed key: the pose must appear at this frame of the result")
    joints: list[Annotated[str, Field(min_length=1, max_length=128)]] | None = Field(
        None, max_length=256, description="partial key: only these joints count ('root' names the root segment)")


class KeyposeRequest(_Strict):
    keys: list[KeySpec] = Field(min_length=1, max_length=MAX_KEYS)
    seed: int = Field(0, ge=0, le=SEED_MAX)
    method: Literal["precise", "fast", "paper", "restarts", "refine", "gradient"] = Field(
        "precise", description="precise: best of 512 random latents, Adam on z from the 4 best, then Adam on the "
                               "generator's detail code; fast: the same without the detail code; paper: one "
                               "CMA-ES run; the fields below override the method's settings")
    max_iter: int = Field(300, ge=1, le=MAX_ITER, description="CMA-ES generations (or Adam steps), and detail steps")
    restarts: int | None = Field(None, ge=1, le=MAX_RESTARTS, description="batched CMA-ES runs or Adam starts")
    popsize: int | None = Field(None, ge=4, le=64, description="CMA-ES population (paper: 10)")
    sigma: float | None = Field(None, gt=0.0, le=10.0, allow_inf_nan=False, description="initial step size (paper: 1)")
    tol: float = Field(0.01, ge=0.0, le=100.0, allow_inf_nan=False, description="stop below this error")
    refine_steps: int | None = Field(None, ge=0, le=500, description="Adam refinement steps after CMA-ES")
    detail_steps: int | None = Field(None, ge=0, le=500, description="Adam steps on the detail code (0 = off)")
    detail_weight: float | None = Field(None, ge=0.0, le=1e6, allow_inf_nan=False,
                                        description="weight of the detail code's mean square (precise: 200)")
    weighting: Literal["normalised", "degrees"] = "normalised"
    prior: float = Field(1e-3, ge=0.0, le=10.0, allow_inf_nan=False)
    any_order: bool = Field(False, description="keys may land at any frames (the paper's objective); default: free "
                                               "keys land at non-decreasing frames in the order given")
    ordered: bool | None = Field(None, description="older switch: false is any_order; the order given is the default")
    exact: bool = Field(True, description="the result's BVH is warped so that every key holds exactly (false: the "
                                          "generator's result as it is)")


Finite = Annotated[float, Field(allow_inf_nan=False)]


class PoseKeySpec(_Strict):
    time: float | None = Field(None, ge=0.0, le=MAX_CLIP_SECONDS, allow_inf_nan=False,
                               description="seconds from the start of the generated clip (or give frame)")
    frame: float | None = Field(None, ge=0.0, le=MAX_EXPORT_FRAMES, allow_inf_nan=False,
                                description="or: frame number at the request's fps (may be fractional)")
    rotations: dict[Annotated[str, Field(max_length=128)], list[Finite]] = Field(
        max_length=256, description="every joint's local rotation, by joint name: quaternion [x, y, z, w] or Euler "
                                    "degrees in the joint's BVH channel order (see rotation); joints above the "
                                    "model's root (a fixed top joint) are not used")
    root_location: list[Finite] = Field(min_length=3, max_length=3,
                                        description="world position of the model's root joint (GET /api/info "
                                                    "joint_names; cm, Y up, as in the model's BVH)")
    label: str = Field("", max_length=120)


class PoseKeysRequest(_Strict):
    keys: list[PoseKeySpec] = Field(min_length=1, max_length=MAX_KEYS, description="in increasing time order")
    rotation: Literal["quaternion", "euler"] = Field("quaternion", description="quaternion: [x, y, z, w] "
                                                     "(scalar last); euler: degrees, intrinsic, in each joint's "
                                                     "BVH channel order (Zrotation Xrotation Yrotation: [z, x, y])")
    fps: float | None = Field(None, ge=MIN_EXPORT_FPS, le=MAX_EXPORT_FPS, allow_inf_nan=False,
                              description="rate that key frames are counted at (default: out_fps)")
    out_fps: float | None = Field(None, ge=MIN_EXPORT_FPS, le=MAX_EXPORT_FPS, allow_inf_nan=False,
                                  description="frame rate of the result's BVH (default: the model's); each key "
                                              "holds exactly at output frame round(time * out_fps)")
    seed: int = Field(0, ge=0, le=SEED_MAX)
    method: Literal["precise", "fast", "paper", "restarts", "refine", "gradient"] = "precise"
    max_iter: int = Field(300, ge=1, le=MAX_ITER, description="search budget (as for /api/keypose)")
    cleanup: bool = Field(False, description="foot-contact clean-up before the warp (the keys still win)")


class InterpolateRequest(_Strict):
    a: ItemId
    b: ItemId
    t: float = Field(ge=0.0, le=1.0, allow_inf_nan=False, description="0 gives a, 1 gives b")
    keep: bool = Field(False, description="keep in the session store; otherwise it lives among the last "
                                          "few interpolations only (slider previews)")


class TransitionRequest(_Strict):
    a: ItemId
    b: ItemId
    via: Literal["search", "paper"] = Field("search", description="search: a searched clip, low-passed, seams "
                                                                  "inertialized, feet pinned; paper: frame t of "
                                                                  "G(z(s_t))")


class ComposeRequest(_Strict):
    segments: list[ItemId] = Field(min_length=1, max_length=MAX_SEGMENTS, description="result ids, in order")
    hold: bool | list[bool] | None = Field(None, description="play each segment's whole clip before its "
                                                             "transition (one flag, or one per segment)")
    overlap: int = Field(4, ge=0, le=29, description="frames crossfaded at each seam (via paper)")
    via: Literal["search", "paper"] = Field("search", description="transitions: searched, inertialized, feet "
                                                                  "pinned (smooth), or the paper's, crossfaded")


class DataOpenRequest(_Strict):
    path: str = Field(min_length=1, max_length=1024, description="path relative to the data root "
                                                                 "(as listed by GET /api/data/clips)")


class ItemSummary(BaseModel):
    id: str
    kind: str = Field(description="clip, sample, keypose, interpolate, transition, compose or cleanup")
    label: str
    frames: int
    fps: float
    has_latent: bool
    key_frames: list[int] = Field(description="frames of this item where key poses landed (keypose results)")
    parents: list[str] = Field(default_factory=list, description="ids this item was made from")
    meta: dict = Field(default_factory=dict)


class ItemDetail(ItemSummary):
    latent: list[float] | None = None
    detail: list[list[float]] | None = Field(None, description="detail code (C x T) of a detail-refined key-pose result")


class ClipResponse(ItemSummary):
    source: str
    bvh: str


class ResultsResponse(BaseModel):
    results: list[ItemSummary]


class InterpolateResponse(ItemSummary):
    bvh: str = Field(description="the clip as BVH at the model's frame rate")


class InfoResponse(BaseModel):
    latent_dim: int
    fps: float
    frames: int
    channel_names: list[str]
    joint_names: list[str]
    rotation: str
    model: str
    model_info: dict
    limits: dict
    data_root: str | None
    cleanup: bool


class SkeletonResponse(BaseModel):
    joint_names: list[str]
    parents: list[int] = Field(description="parent index of each joint (-1: the top joint)")
    offsets: list[list[float]] = Field(description="each joint's OFFSET from its parent (cm, Y up)")
    channels: list[list[str]] = Field(description="each joint's BVH channels, in file order")
    root: str = Field(description="the model's root joint: root_location of /api/keypose/poses is its position")
    fps: float = Field(description="the model's frame rate")
    clip_seconds: float = Field(description="how long one generated clip lasts (keys must fall within it)")


class SessionResponse(BaseModel):
    token: str = Field(description="send it as the X-DCMM-Token header of every other /api request")
    header: str = Field(TOKEN_HEADER, description="the header's name")
    store_bytes: int = Field(description="memory budget of this session's results; the oldest go first")


class JobStatus(BaseModel):
    id: str
    status: Literal["queued", "running", "done", "cancelled", "failed"]
    iteration: int
    max_iter: int = Field(description="the most iterations this search reports: CMA-ES generations or Adam steps "
                                      "on z, then refinement and detail steps")
    best_error: float | None
    elapsed_s: float
    result_id: str | None
    stop_reason: str | None = Field(None, description="converged, max_iter, time_limit or cancelled")
    error: str | None


class DataEntry(BaseModel):
    path: str
    size: int


class DataListResponse(BaseModel):
    root: str
    total: int
    offset: int
    clips: list[DataEntry]


# --------------------------------------------------------------------------------------------
# Session store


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
    warp_keys: list | None = None  # key-pose result: its keys, met exactly in its BVH (dcmm.warp); None: raw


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


def _new_id(prefix: str) -> str:
    return f"{prefix}{secrets.token_hex(6)}"


# --------------------------------------------------------------------------------------------
# Jobs


@dataclass
class Job:
    id: str
    max_iter: int
    time_limit: float
    status: str = "queued"
    iteration: int = 0
    best_error: float | None = None
    created: float = field(default_factory=time.monotonic)
    started: float | None = None
    finished: float | None = None
    result_id: str | None = None
    stop_reason: str | None = None
    error: str | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    owner: Session | None = None  # the session that started it (only it sees the job and gets the result)

    def to_json(self) -> JobStatus:
        end = self.finished or time.monotonic()
        return JobStatus(id=self.id, status=self.status, iteration=self.iteration, max_iter=self.max_iter,
                         best_error=self.best_error, elapsed_s=(end - self.started) if self.started else 0.0,
                         result_id=self.result_id, stop_reason=self.stop_reason, error=self.error)

    @property
    def active(self) -> bool:
        return self.status in ("queued", "running")


# --------------------------------------------------------------------------------------------
# Data root: a folder (BVH files and .zip archives inside it) or one .zip, read in place


class DataRoot:
    def __init__(self, root: str | os.PathLike, max_file_bytes: int = MAX_DATA_FILE_BYTES):
        self.path = Path(root).expanduser().resolve()
        if not self.path.exists():
            raise FileNotFoundError(f"data root not found: {root}")
        self.is_zip = self.path.is_file()
        if self.is_zip and not zipfile.is_zipfile(self.path):
            raise ValueError(f"data root {root} is a file but not a .zip archive")
        self.max_file_bytes = max_file_bytes
        self._cache: tuple[float, list[tuple[str, int]]] | None = None
        self._lock = threading.Lock()

    def entries(self) -> list[tuple[str, int]]:
        """``(path, size)`` of every BVH, sorted; ``archive.zip::member`` for zip members in a folder."""
        with self._lock:
            if self._cache and time.monotonic() - self._cache[0] < 30.0:
                return self._cache[1]
            if self.is_zip:
                out = self._zip_entries(self.path, "")
            else:
                out = []
                for dirpath, dirnames, filenames in os.walk(self.path):  # symlinked folders are not followed
                    dirnames.sort()
                    for name in sorted(filenames):
                        p = Path(dirpath) / name
                        rel = p.relative_to(self.path).as_posix()
                        low = name.lower()
                        if low.endswith(".bvh") and p.is_file() and self._inside(p):
                            out.append((rel, p.stat().st_size))
                        elif low.endswith(".zip") and p.is_file() and self._inside(p) and zipfile.is_zipfile(p):
                            out += self._zip_entries(p, rel + "::")
            self._cache = (time.monotonic(), out)
            return out

    @staticmethod
    def _zip_entries(archive: Path, prefix: str) -> list[tuple[str, int]]:
        with zipfile.ZipFile(archive) as zf:
            return sorted((prefix + i.filename, i.file_size) for i in zf.infolist()
                          if i.filename.lower().endswith(".bvh") and not i.is_dir() and _safe_rel(i.filename))

    def _inside(self, p: Path) -> bool:
        try:
            return p.resolve().is_relative_to(self.path)
        except OSError:
            return False

    def read(self, rel: str) -> str:
        """The text of the BVH at ``rel``; 403 for a path outside the root, 404 if there is none."""
        outer, sep, member = rel.partition("::")
        if self.is_zip:
            if sep:
                raise HTTPException(403, f"{rel!r}: the data root is one archive; name its members directly")
            outer, member = "", rel
        _check_rel(outer or member, rel)
        if member:
            _check_rel(member, rel)
        if not (member or outer).lower().endswith(".bvh"):
            raise HTTPException(403, f"{rel!r}: only .bvh files can be opened from the data root")
        if self.is_zip or sep:
            archive = self.path if self.is_zip else self._resolve(outer, rel)
            if not archive.is_file() or not zipfile.is_zipfile(archive):
                raise HTTPException(404, f"{rel!r}: no such archive in the data root")
            with zipfile.ZipFile(archive) as zf:
                try:
                    info = zf.getinfo(member)
                except KeyError:
                    raise HTTPException(404, f"{rel!r}: no such clip in the data root") from None
                self._check_size(rel, info.file_size)
                try:
                    data = zf.read(info)
                except (zipfile.BadZipFile, zlib.error, EOFError) as e:  # bad CRC, truncated or corrupt member
                    raise HTTPException(422, f"{rel!r}: the archive member cannot be read ({e})") from None
        else:
            p = self._resolve(outer, rel)
            if not p.is_file():
                raise HTTPException(404, f"{rel!r}: no such clip in the data root")
            self._check_size(rel, p.stat().st_size)
            data = p.read_bytes()
        return _decode_text(data, rel)

    def _resolve(self, rel: str, shown: str) -> Path:
        p = (self.path / rel).resolve()
        if not p.is_relative_to(self.path):
            raise HTTPException(403, f"{shown!r} resolves outside the data root")
        return p

    def _check_size(self, rel: str, size: int) -> None:
        if size > self.max_file_bytes:
            raise HTTPException(413, f"{rel!r} is {size} bytes; clips larger than {self.max_file_bytes} "
                                     "bytes are not opened")


_DRIVE_RE = re.compile(r"^[A-Za-z]:")


def _safe_rel(rel: str) -> bool:
    if not rel or "\x00" in rel or rel.startswith(("/", "\\")) or _DRIVE_RE.match(rel):
        return False
    return ".." not in re.split(r"[\\/]+", rel)


def _check_rel(rel: str, shown: str) -> None:
    """403 for absolute paths, drive letters, NUL bytes and any '..' component."""
    if not rel or "\x00" in rel:
        raise HTTPException(403, f"{shown!r} is not a valid data path")
    if rel.startswith(("/", "\\")) or _DRIVE_RE.match(rel) or rel.startswith("~"):
        raise HTTPException(403, f"{shown!r}: absolute paths are not allowed; give a path relative to the "
                                 "data root")
    if ".." in re.split(r"[\\/]+", rel):
        raise HTTPException(403, f"{shown!r}: '..' is not allowed; paths must stay inside the data root")


def _decode_text(data: bytes, name: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise HTTPException(422, f"{name}: not a UTF-8 text file ({e.reason} at byte {e.start})") from None


# --------------------------------------------------------------------------------------------
# Middleware: body size limit (counted as the body arrives), clients (Host, Origin, token)


async def _send_json(send, status: int, detail: str) -> None:
    await JSONResponse({"detail": detail}, status_code=status)(
        {"type": "http"}, None, send)  # a JSONResponse only uses ``send``


class _BodyTooLarge(Exception):
    pass


class BodyLimitMiddleware:
    """413 for a request body over its limit (uploads get a larger one), before any parsing.

    A stated Content-Length is checked at once; the body itself is counted byte by byte as it
    arrives (chunked bodies have no length), and reading stops at the first byte over the limit:
    nothing past it is parsed or spooled. The app's own answer to the cut-off body is replaced by
    the 413."""

    def __init__(self, app, upload_bytes: int, json_bytes: int):
        self.app, self.upload_bytes, self.json_bytes = app, upload_bytes, json_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT", "PATCH", "DELETE"):
            return await self.app(scope, receive, send)
        limit = self.upload_bytes + 64 * 1024 if scope["path"] == "/api/clips" else self.json_bytes
        length = dict(scope.get("headers") or []).get(b"content-length")
        if length is not None:
            if not length.isdigit():
                return await _send_json(send, 400, "invalid Content-Length header")
            if int(length) > limit:
                return await _send_json(send, 413, f"request body of {int(length)} bytes is over the limit of "
                                                   f"{limit} bytes")
        seen, over, started = 0, False, False

        async def counted_receive():
            nonlocal seen, over
            if over:
                raise _BodyTooLarge
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    over = True
                    raise _BodyTooLarge
            return message

        async def guarded_send(message):
            nonlocal started
            if over:  # the app answered the cut-off body (a 400 or 422): the 413 goes instead
                return
            started = True
            await send(message)

        try:
            await self.app(scope, counted_receive, guarded_send)
        except _BodyTooLarge:
            pass
        if over and not started:
            await _send_json(send, 413, f"request body is over the limit of {limit} bytes (stopped reading "
                                        f"after {seen} bytes)")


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
            return await _send_json(send, 400, "invalid host header")
        path, method = scope["path"], scope["method"]
        if not path.startswith("/api/"):
            return await self.app(scope, receive, send)
        origin = headers.get("origin")
        if headers.get("sec-fetch-site") == "cross-site" or (
                origin is not None and host_of(origin.partition("://")[2]) != host_of(host)):
            return await _send_json(send, 403, "cross-site requests are refused: use the editor page this server "
                                               "serves, or a script with the token")
        if (method, path) not in self.PUBLIC:
            token = headers.get(TOKEN_HEADER.lower())
            if token is None and method == "GET" and path.endswith("/bvh"):
                token = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [None])[0]
            session = self.sessions.find(token)
            if session is None:
                return await _send_json(send, 401, f"missing or unknown {TOKEN_HEADER} header: the editor page "
                                                   "gets a token from GET /api/session; scripts use the token "
                                                   "`dcmm serve` prints (and writes to its token file)")
            scope.setdefault("state", {})["session"] = session
        await self.app(scope, receive, send)


_api_token = APIKeyHeader(name=TOKEN_HEADER, auto_error=False, scheme_name="token",
                          description="a session token: from GET /api/session (the editor page) or the master "
                                      "token `dcmm serve` prints and writes to ~/.config/dcmm/server-PORT.json")


def current_session(request: Request, _token: str | None = Security(_api_token)) -> Session:
    """The caller's session (:class:`ClientMiddleware` checked the token before the body was read)."""
    session = request.scope.get("state", {}).get("session")
    if session is None:
        raise HTTPException(401, f"missing or unknown {TOKEN_HEADER} header")
    return session


Sess = Annotated[Session, Depends(current_session)]


LOOPBACK_NAMES = ["localhost", "127.0.0.1", "::1"]


def serve_hosts(host: str, allow: list[str] | None = None) -> tuple[list[str], bool]:
    """(Host headers to accept, loopback?) for a server listening on ``host``.

    Loopback: its names (``::1`` too, so a browser at ``http://[::1]:8000/`` is accepted). Another
    address: that address plus the names in ``allow`` (what clients type in the address bar); a
    wildcard address (0.0.0.0, ::) has no name of its own, so ``allow`` must name one."""
    import ipaddress

    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        ip = None
    if host == "localhost" or (ip is not None and ip.is_loopback):
        return LOOPBACK_NAMES + list(allow or []), True
    names = list(allow or [])
    if ip is None or not ip.is_unspecified:
        names.insert(0, host)
    if not names:
        raise InputError(f"--host {host} listens on every address: name the host names clients will use with "
                         "--allow-host NAME (the Host header is checked against them, against DNS rebinding)")
    return names, False


def token_file(port: int) -> Path:
    """Where ``dcmm serve`` writes its URL and token for scripts: ``~/.config/dcmm/server-PORT.json``
    (``$XDG_CONFIG_HOME`` if set), readable by the owner only."""
    base = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return base / "dcmm" / f"server-{port}.json"


def write_token_file(path: Path, url: str, token: str) -> Path:
    """Write ``{"url", "header", "token"}`` to ``path`` with owner-only permissions (0600, folder 0700)."""
    import json

    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600)  # an older file keeps its mode through O_CREAT
        json.dump({"url": url, "header": TOKEN_HEADER, "token": token}, f)
    return path


# --------------------------------------------------------------------------------------------
# The app


def _error_without_input(error: dict) -> dict:
    """A validation error as ``{loc, msg, type}``: where and what, without the offending value."""
    loc = [p if isinstance(p, (str, int)) else str(p) for p in error.get("loc", ())]
    msg = str(error.get("msg", "invalid value"))
    if error.get("type") == "finite_number" or "nan" in msg.lower().split():
        msg = "must be a finite number"
    return {"loc": loc, "msg": msg[:300], "type": str(error.get("type", "value_error"))}


def _finite(v: float | None) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def create_app(model_path: str | os.PathLike | None = None, data_root: str | os.PathLike | None = None, *,
               model=None, store_bytes: int = STORE_BYTES, max_sessions: int = MAX_SESSIONS,
               max_upload_bytes: int = MAX_UPLOAD_BYTES, max_iter_limit: int = MAX_ITER,
               job_time_limit_s: float = 120.0, job_workers: int = 1, max_pending_jobs: int = 256,
               allowed_hosts: list[str] | None = None, token: str | None = None,
               open_session: bool = True, clock: Callable[[], float] = time.monotonic,
               on_progress: Callable[[Job], None] | None = None) -> FastAPI:
    """The editing API and editor page for one model.

    ``model_path``: a DCMM model file (default: the shipped model); ``model``: an already loaded
    :class:`dcmm.modelfile.LoadedModel` to use instead (tests share one; ``model_path`` then only
    names it). ``data_root``: a folder or a .zip whose BVH clips ``/api/data/*`` lists and opens
    (read in place, nothing outside it).
    ``max_iter_limit`` (at most 2000) and ``job_time_limit_s`` bound every search; ``job_workers``
    searches run at once, up to ``max_pending_jobs`` wait. ``allowed_hosts``: accepted Host headers
    (against DNS rebinding; ``dcmm serve`` always passes a list).
    ``token``: the master client token (default: a new random one, ``app.state.token``); every
    ``/api`` request but ``GET /api/info`` and ``GET /api/session`` carries a session token in the
    ``X-DCMM-Token`` header. ``GET /api/session`` gives each same-origin editor page a token and a
    store of its own (``store_bytes``, at most ``max_sessions`` pages); with ``open_session=False``
    (a server on the network) it does so only for a caller that shows the master token.
    ``clock`` measures a job's time against its limit and ``on_progress(job)`` is called from the worker
    after every search iteration, before the cancel and time checks: tests use both to hold a job at
    a known iteration and move time on, so that no test depends on the machine's speed.
    """
    from dcmm.edit import (Key, KeyObjective, SearchConfig, channel_weights, compose, interpolate, key_from_motion,
                           lerp_details, method_config, search_keys, slerp)
    from dcmm.transition import TransitionConfig, make_transition
    from dcmm.transition import compose as compose_search
    from dcmm.generate import clip_to_motion, generate, sample_latents
    from dcmm.warp import exact_motion
    from dcmm.generate import local_to_motion
    from dcmm.posekeys import exact_pose_keys, search_keys_of
    from dcmm.modelfile import DEFAULT_MODEL, load_model

    m = model if model is not None else load_model(model_path)
    if m.kind != "dcmm":
        raise ValueError(f"the editor needs a DCMM generator model, not a {m.kind!r} model")
    G, spec = m.net, m.spec
    T, N = G.cfg.frames, m.latent_dim
    max_iter_limit = max(1, min(int(max_iter_limit), MAX_ITER))
    data = DataRoot(data_root) if data_root is not None else None
    try:
        from dcmm.cleanup import clean_foot_contacts
    except ImportError:  # the clean-up module is optional
        clean_foot_contacts = None

    sessions = Sessions(token or secrets.token_urlsafe(24), store_bytes, max_sessions)
    jobs: OrderedDict[str, Job] = OrderedDict()
    jobs_lock = threading.Lock()
    executor = ThreadPoolExecutor(max_workers=max(1, job_workers), thread_name_prefix="dcmm-search")
    model_name = Path(model_path).name if model_path else (DEFAULT_MODEL.name if model is None else "model")

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        with jobs_lock:
            for job in jobs.values():
                job.cancel.set()
        executor.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(title="DCMM editor API", version="1",
                  description="Key-pose search, interpolation, transitions and timelines in the latent space "
                              "of a DCMM motion GAN. Errors are JSON `{\"detail\": ...}` with a 4xx status.",
                  docs_url=None, redoc_url=None, lifespan=lifespan)  # no CDN-loaded doc pages: offline
    app.state.sessions, app.state.jobs, app.state.model = sessions, jobs, m
    app.state.token = sessions.master.token
    app.add_middleware(BodyLimitMiddleware, upload_bytes=max_upload_bytes, json_bytes=MAX_JSON_BYTES)
    app.add_middleware(ClientMiddleware, sessions=sessions, allowed_hosts=allowed_hosts)  # outermost

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        """422 naming each bad field and the problem, never echoing the value (NaN, Infinity or a
        200 MB string would not serialise or would be sent back whole)."""
        return JSONResponse({"detail": [_error_without_input(e) for e in exc.errors()]}, status_code=422)

    @app.exception_handler(BVHError)
    async def _bvh_error(request: Request, exc: BVHError):
        return JSONResponse({"detail": str(exc)}, status_code=422)

    @app.exception_handler(SkeletonMismatchError)
    async def _skeleton_error(request: Request, exc: SkeletonMismatchError):
        return JSONResponse({"detail": str(exc)}, status_code=422)

    # ---- helpers -----------------------------------------------------------------------------

    def summary(item: Item) -> dict:
        frames, fps = (len(item.x), spec.fps) if item.x is not None else (item.motion.num_frames, item.motion.fps)
        return dict(id=item.id, kind=item.kind, label=item.label, frames=frames, fps=fps,
                    has_latent=item.z is not None, key_frames=item.key_frames, parents=item.parents,
                    meta=item.meta)

    def generated(store: Store, kind: str, label: str, x: np.ndarray, z: np.ndarray | None = None,
                  scratch: bool = False, **extra) -> Item:
        item = Item(id=_new_id("r"), kind=kind, label=label, x=np.asarray(x, np.float32),
                    z=None if z is None else np.asarray(z, np.float64), **extra)
        return store.add(item, scratch=scratch)

    def motion_of(item: Item, fps: float | None = None, cleanup: bool = False, source: str | None = None) -> Motion:
        """A generated item decoded (clean-up, resampling), warped to meet its keys where it has them."""
        if item.warp_keys is None:
            return clip_to_motion(spec, item.x, fps, source=source or item.label, cleanup=cleanup)
        return exact_motion(spec, item.x, item.warp_keys, item.key_frames, fps, cleanup, source=source or item.label)[0]

    def bvh_of(store: Store, item: Item, fps: float | None = None) -> str:
        """The item as BVH at its own rate (cached) or resampled to ``fps`` (at most MAX_EXPORT_FRAMES);
        a key-pose result is warped to meet its keys exactly at that rate."""
        own_fps, frames = (spec.fps, len(item.x)) if item.x is not None else (item.motion.fps, item.motion.num_frames)
        if fps is None or abs(fps - own_fps) < 1e-6 * fps:
            if item.bvh_text is None:
                item.bvh_text = format_bvh(motion_of(item) if item.x is not None else item.motion)
                store.resized(item)
            return item.bvh_text
        out_frames = math.floor(frames / own_fps * fps) + 1  # checked before anything is allocated
        if out_frames > MAX_EXPORT_FRAMES:
            raise HTTPException(422, f"{item.label} lasts {frames / own_fps:.1f} s: at {fps:g} fps that is "
                                     f"{out_frames} frames, over the export limit of {MAX_EXPORT_FRAMES}; "
                                     f"choose fps <= {math.floor(MAX_EXPORT_FRAMES * own_fps / frames)}")
        if item.x is not None:
            return format_bvh(motion_of(item, fps))
        from dcmm.kinematics import local_to_values, motion_to_local, resample_local

        lrot, lpos = resample_local(*motion_to_local(item.motion), item.motion.fps, fps)
        sk = item.motion.skeleton
        return format_bvh(Motion(skeleton=sk, frame_time=1.0 / fps, values=local_to_values(sk, lrot, lpos),
                                 source=item.label))

    def latent_of(store: Store, item_id: str, what: str) -> tuple[np.ndarray, np.ndarray | None]:
        """(z, detail code or None) of an item."""
        item = store.get(item_id)
        if item.z is None:
            raise HTTPException(422, f"{what} {item_id!r} ({item.kind}) has no latent: only samples, key-pose "
                                     "results and kept interpolations can be interpolated or joined; run a "
                                     "key-pose search on a clip to get one")
        return item.z, item.detail

    def joint_mask(joints: list[str] | None) -> np.ndarray | None:
        if not joints:
            return None
        mask = np.zeros(spec.dim)
        for j in joints:
            try:
                mask[spec.joint_channels(j)] = 1.0
            except KeyError:
                raise HTTPException(422, f"no joint {j!r} in the model's skeleton; joints are "
                                         f"{spec.skeleton.names} (and 'root')") from None
        if not mask.any():
            raise HTTPException(422, f"joints {joints} have no channels the model uses")
        return mask

    def make_key(store: Store, i: int, k: KeySpec) -> Key:
        item = store.get(k.clip_id)
        if k.target_frame is not None and k.target_frame >= T:
            raise HTTPException(422, f"key {i}: target_frame {k.target_frame} is outside the generated clip "
                                     f"(0..{T - 1})")
        label = f"{item.label}:{k.frame}"
        if item.x is not None:
            if k.frame >= len(item.x):
                raise HTTPException(422, f"key {i}: frame {k.frame} is outside {item.id} (0..{len(item.x) - 1})")
            return Key(pose=np.asarray(item.x[k.frame], np.float64), mask=joint_mask(k.joints),
                       frame=k.target_frame, label=label)
        if k.frame >= item.motion.num_frames:
            raise HTTPException(422, f"key {i}: frame {k.frame} is outside {item.id} "
                                     f"(0..{item.motion.num_frames - 1})")
        mask = joint_mask(k.joints)  # validates the names with a clear message
        key = key_from_motion(spec, item.motion, k.frame, None, k.target_frame)
        key.mask, key.label = mask, label
        return key

    def add_motion(store: Store, text: str, name: str, source: str) -> Item:
        """Parse and check a BVH clip, then store it (nothing is stored when a check fails)."""
        motion = parse_bvh(text, source=name)  # BVHError -> 422
        spec.check_skeleton(motion.skeleton, name)  # SkeletonMismatchError -> 422
        if motion.num_frames < 1:
            raise HTTPException(422, f"{name}: the clip has no frames")
        seconds = motion.num_frames * motion.frame_time
        if seconds > MAX_CLIP_SECONDS:
            raise HTTPException(422, f"{name}: {motion.num_frames} frames of {motion.frame_time:g} s last "
                                     f"{seconds:.0f} s, over this server's limit of {MAX_CLIP_SECONDS:.0f} s "
                                     "per clip (check the 'Frame Time:' line, or cut the clip)")
        label = PurePosixPath(name.replace("\\", "/").split("::")[-1]).name[:120] or "clip"
        return store.add(Item(id=_new_id("c"), kind="clip", label=label, motion=motion, source=source,
                              bvh_text=text))

    def clip_response(item: Item) -> dict:
        return summary(item) | {"source": item.source, "bvh": item.bvh_text}

    def run_job(job: Job, keys: list[Key], cfg: SearchConfig, parents: list[str], exact: bool = True,
                finish: Callable | None = None) -> None:
        """Run a search as ``job``; ``finish(job, result) -> Item`` stores its result (default: a key-pose
        result warped to ``keys`` when ``exact``)."""
        if job.cancel.is_set():
            job.status, job.stop_reason, job.finished = "cancelled", "cancelled", time.monotonic()
            return
        job.status, job.started = "running", time.monotonic()
        started = clock()

        def progress(iteration: int, best: float) -> bool:
            job.iteration, job.best_error = iteration, _finite(best)
            if on_progress is not None:
                on_progress(job)
            if job.cancel.is_set():
                job.stop_reason = "cancelled"
                return True
            if clock() - started > job.time_limit:
                job.stop_reason = "time_limit"
                return True
            return False

        try:
            r = search_keys(G, spec, keys, cfg, callback=progress)
        except Exception as e:  # noqa: BLE001 - reported through the job, the server goes on
            job.status, job.error, job.finished = "failed", f"{type(e).__name__}: {e}", time.monotonic()
            return
        if job.cancel.is_set():
            job.status, job.stop_reason, job.finished = "cancelled", "cancelled", time.monotonic()
            return
        job.stop_reason = job.stop_reason or ("converged" if r.error < cfg.tol else "max_iter")
        item = finish(job, r) if finish is not None else generated(job.owner.store, "keypose", f"keypose {len(keys)} key{'s' if len(keys) != 1 else ''} seed {cfg.seed}",
                         r.clip, r.z, detail=r.detail, key_frames=[int(f) for f in r.key_frames], parents=parents,
                         warp_keys=keys if exact else None,
                         meta={"error": _finite(r.error), "key_errors_deg": [_finite(e) for e in r.key_errors_deg],
                               "iterations": r.iterations, "evaluations": r.evaluations,
                               "seconds": r.seconds, "stop_reason": job.stop_reason,
                               "keys": [k.label for k in keys], "job_id": job.id,
                               "warp": exact_motion(spec, r.clip, keys, r.key_frames)[1].to_json() if exact else None})
        job.iteration, job.best_error = r.iterations, _finite(r.error)
        job.result_id, job.status, job.finished = item.id, "done", time.monotonic()

    def get_job(session: Session, job_id: str) -> Job:
        with jobs_lock:
            job = jobs.get(job_id)
        if job is None or job.owner is not session:
            raise HTTPException(404, f"no job with id {job_id!r}")
        return job

    # ---- pages -------------------------------------------------------------------------------

    @app.get("/", include_in_schema=False)
    def editor_page():
        return FileResponse(STATIC_DIR / "editor.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    app.mount("/vendor", StaticFiles(directory=VENDOR_DIR), name="vendor")

    # ---- model and session -------------------------------------------------------------------

    # Cheap handlers are ``async``: they answer on the event loop without a worker-thread hop.
    @app.get("/api/info", response_model=InfoResponse, tags=["model"])
    async def info():
        """Facts about the model: latent size, frame rate, clip length, channel and joint names, limits."""
        return InfoResponse(
            latent_dim=N, fps=spec.fps, frames=T, channel_names=spec.names, joint_names=list(spec.skeleton.names),
            rotation=spec.rotation, model=model_name,
            model_info={k: v for k, v in m.info.items() if k in ("steps", "ema")},
            limits={"max_keys": MAX_KEYS, "max_iter": max_iter_limit, "max_restarts": MAX_RESTARTS,
                    "max_samples": MAX_SAMPLES, "max_segments": MAX_SEGMENTS, "max_upload_bytes": max_upload_bytes,
                    "job_time_limit_s": job_time_limit_s, "store_bytes": store_bytes,
                    "max_clip_seconds": MAX_CLIP_SECONDS, "max_export_frames": MAX_EXPORT_FRAMES,
                    "export_fps": [MIN_EXPORT_FPS, MAX_EXPORT_FPS], "token_header": TOKEN_HEADER},
            data_root=str(data.path) if data else None, cleanup=clean_foot_contacts is not None)

    @app.get("/api/skeleton", response_model=SkeletonResponse, tags=["model"])
    async def skeleton(session: Sess):
        """The model's skeleton (what a DCC client checks its bones against and measures its scale by)."""
        return skeleton_response(spec, T)

    @app.get("/api/session", response_model=SessionResponse, tags=["session"],
             responses={403: {"description": "a request from another site"},
                        401: {"description": "a server on the network: show the master token"}})
    async def new_session(request: Request):
        """A token and an empty store for one editor page. Same origin only: a request another site's
        page sends (``Origin`` of another host, ``Sec-Fetch-Site`` other than same-origin or none) is
        refused. On a server listening on the network, only a caller showing the master token gets one."""
        fetch_site = request.headers.get("sec-fetch-site")
        if fetch_site not in (None, "same-origin", "none"):
            raise HTTPException(403, f"Sec-Fetch-Site {fetch_site!r}: a session is given to this server's own "
                                     "page only")
        if not open_session and sessions.find(request.headers.get(TOKEN_HEADER)) is not sessions.master:
            raise HTTPException(401, f"this server listens on the network: open the editor with the URL "
                                     f"`dcmm serve` printed (it holds the token), or send {TOKEN_HEADER}")
        session = sessions.mint()
        return JSONResponse(SessionResponse(token=session.token, store_bytes=store_bytes).model_dump(),
                            headers={"Cache-Control": "no-store"})

    @app.get("/api/results", response_model=ResultsResponse, tags=["results"])
    async def list_results(session: Sess):
        """Every clip and result in this session's store, oldest first."""
        return {"results": [summary(i) for i in session.store.list()]}

    @app.post("/api/sample", response_model=ResultsResponse, tags=["results"])
    def sample(req: SampleRequest, session: Sess):
        """``n`` random clips from the model (reproducible from ``seed``)."""
        z = sample_latents(req.n, N, req.seed).numpy()
        clips = generate(G, z)
        return {"results": [summary(generated(session.store, "sample", f"sample {req.seed}.{i}", clips[i], z[i]))
                            for i in range(req.n)]}

    # ---- clips in ------------------------------------------------------------------------------

    @app.post("/api/clips", response_model=ClipResponse, tags=["clips"],
              responses={413: {"description": "file too large"}, 422: {"description": "bad BVH or skeleton"}})
    def upload_clip(session: Sess, file: UploadFile = File(description="a BVH file with the model's skeleton")):
        """Upload a BVH clip (the model's skeleton, at most the upload limit)."""
        data_bytes = file.file.read(max_upload_bytes + 1)
        if len(data_bytes) > max_upload_bytes:
            raise HTTPException(413, f"upload is over the limit of {max_upload_bytes} bytes")
        name = file.filename or "upload.bvh"
        item = add_motion(session.store, _decode_text(data_bytes, name), name, source=f"upload:{PurePosixPath(name).name}")
        return clip_response(item)

    @app.get("/api/data/clips", response_model=DataListResponse, tags=["clips"])
    def data_clips(session: Sess, q: str | None = Query(None, max_length=200, description="case-insensitive substring filter"),
                   offset: int = Query(0, ge=0, le=10_000_000), limit: int = Query(500, ge=1, le=MAX_LIST)):
        """BVH clips under the data root (``--data``), paths relative to it."""
        if data is None:
            raise HTTPException(404, "no data root configured: start the server with --data FOLDER_OR_ZIP")
        entries = data.entries()
        if q:
            ql = q.lower()
            entries = [e for e in entries if ql in e[0].lower()]
        page = entries[offset:offset + limit]
        return {"root": str(data.path), "total": len(entries), "offset": offset,
                "clips": [{"path": p, "size": s} for p, s in page]}

    @app.post("/api/data/open", response_model=ClipResponse, tags=["clips"],
              responses={403: {"description": "path outside the data root"}, 404: {"description": "no such clip"}})
    def data_open(req: DataOpenRequest, session: Sess):
        """Open a clip from the data root (paths must stay inside it)."""
        if data is None:
            raise HTTPException(404, "no data root configured: start the server with --data FOLDER_OR_ZIP")
        text = data.read(req.path)
        return clip_response(add_motion(session.store, text, req.path, source=f"data:{req.path}"))

    # ---- key-pose search jobs ----------------------------------------------------------------

    @app.post("/api/keypose", response_model=JobStatus, status_code=202, tags=["search"],
              responses={429: {"description": "too many searches waiting"}})
    def keypose(req: KeyposeRequest, session: Sess):
        """Start a key-pose search (CMA-ES); poll ``GET /api/jobs/{id}`` for progress and the result."""
        if req.max_iter > max_iter_limit:
            raise HTTPException(422, f"max_iter {req.max_iter} is over this server's limit of {max_iter_limit}")
        keys = [make_key(session.store, i, k) for i, k in enumerate(req.keys)]
        ordered = not req.any_order and req.ordered is not False
        if ordered:
            try:  # refuse an order the keys cannot take now rather than fail the job later
                KeyObjective(G, keys, channel_weights(spec, req.weighting), 0.0, spec, ordered=True)
            except ValueError as e:
                raise HTTPException(422, str(e)) from None
        given = dict(popsize=req.popsize, sigma=req.sigma, restarts=req.restarts, refine_steps=req.refine_steps,
                     detail_steps=req.detail_steps, detail_weight=req.detail_weight)
        cfg = method_config(req.method, max_iter=req.max_iter, tol=req.tol, weighting=req.weighting, prior=req.prior,
                            ordered=ordered,
                            seed=req.seed, threads=1, **{k: v for k, v in given.items() if v is not None})
        job = enqueue(Job(id=_new_id("j"), max_iter=cfg.budget, time_limit=job_time_limit_s, owner=session))
        parents = list(dict.fromkeys(k.clip_id for k in req.keys))
        executor.submit(run_job, job, keys, cfg, parents, req.exact)
        return job.to_json()

    def enqueue(job: Job) -> Job:
        """Register a new job (429 when too many wait), forgetting the oldest finished ones."""
        with jobs_lock:
            if sum(j.active for j in jobs.values()) >= max_pending_jobs:
                raise HTTPException(429, f"{max_pending_jobs} searches are already waiting or running; "
                                         "try again later or cancel one")
            jobs[job.id] = job
            while len(jobs) > max(1000, max_pending_jobs):  # forget the oldest finished jobs
                old = next((k for k, j in jobs.items() if not j.active), None)
                if old is None:
                    break
                del jobs[old]
        return job

    @app.post("/api/keypose/poses", response_model=JobStatus, status_code=202, tags=["search"],
              responses={422: {"description": "joints missing, times out of order or beyond one clip"},
                         429: {"description": "too many searches waiting"}})
    def keypose_poses(req: PoseKeysRequest, session: Sess):
        """Search through keys given as raw poses (a DCC's keyframes: per key a time, every joint's local
        rotation, the root's location); poll ``GET /api/jobs/{id}``. The result's BVH, at ``out_fps``,
        starts where the first key stands (its root location and heading) and meets every key exactly
        (motion warping, :mod:`dcmm.posekeys`). All keys must fall within one generated clip."""
        if req.max_iter > max_iter_limit:
            raise HTTPException(422, f"max_iter {req.max_iter} is over this server's limit of {max_iter_limit}")
        try:
            pose_keys, out_fps = pose_keys_of(spec, T, req)
        except InputError as e:
            raise HTTPException(422, str(e)) from None
        keys = search_keys_of(spec, pose_keys, T)
        cfg = method_config(req.method, max_iter=req.max_iter, seed=req.seed, threads=1, ordered=True)
        job = enqueue(Job(id=_new_id("j"), max_iter=cfg.budget, time_limit=job_time_limit_s, owner=session))

        def finish(job: Job, r) -> Item:
            lrot, lpos, frames, report = exact_pose_keys(spec, r.clip, pose_keys, out_fps, cleanup=req.cleanup)
            label = f"keyframes {len(keys)} key{'s' if len(keys) != 1 else ''} seed {req.seed}"
            return job.owner.store.add(Item(
                id=_new_id("r"), kind="keyframes", label=label, motion=local_to_motion(spec, lrot, lpos, out_fps, label),
                z=np.asarray(r.z, np.float64), detail=r.detail, key_frames=frames,
                meta={"error": _finite(r.error), "search_key_frames": [int(f) for f in r.key_frames],
                      "stop_reason": job.stop_reason, "job_id": job.id, "warp": report.to_json()}))

        executor.submit(run_job, job, keys, cfg, [], finish=finish)
        return job.to_json()

    @app.get("/api/jobs/{job_id}", response_model=JobStatus, tags=["search"])
    async def job_status(job_id: str, session: Sess, wait: float = Query(0.0, ge=0.0, le=30.0, allow_inf_nan=False,
                                                          description="long poll: wait up to this many seconds "
                                                                      "for the job to end before answering")):
        """A search's progress (iteration, best error) and, once done, its result id."""
        job = get_job(session, job_id)
        end = time.monotonic() + wait
        while job.active and time.monotonic() < end:
            await asyncio.sleep(0.05)
        return job.to_json()

    @app.post("/api/jobs/{job_id}/cancel", response_model=JobStatus, tags=["search"])
    async def job_cancel(job_id: str, session: Sess):
        """Stop a queued or running search (no result is kept). Cancelling a finished job changes nothing."""
        job = get_job(session, job_id)
        if job.active:
            job.cancel.set()
            if job.status == "queued":
                job.status, job.stop_reason, job.finished = "cancelled", "cancelled", time.monotonic()
        return job.to_json()

    # ---- latent-space edits ------------------------------------------------------------------

    @app.post("/api/interpolate", response_model=InterpolateResponse, tags=["edit"])
    def interpolate_(req: InterpolateRequest, session: Sess):
        """The clip of the latent ``slerp(a, b, t)``; includes its BVH (the slider preview needs no second call)."""
        store = session.store
        (za, da), (zb, db) = latent_of(store, req.a, "a"), latent_of(store, req.b, "b")
        item = generated(store, "interpolate", f"interp {req.t:.2f}", interpolate(G, za, zb, req.t, da, db),
                         slerp(za, zb, req.t), detail=lerp_details(G, da, db, req.t),
                         scratch=not req.keep, parents=[req.a, req.b], meta={"t": req.t})
        return summary(item) | {"bvh": bvh_of(store, item)}

    @app.post("/api/transition", response_model=ItemSummary, tags=["edit"])
    def transition_(req: TransitionRequest, session: Sess):
        """A transition clip that starts like ``a`` and ends like ``b`` (paper 4.3)."""
        store = session.store
        (za, da), (zb, db) = latent_of(store, req.a, "a"), latent_of(store, req.b, "b")
        x = make_transition(G, spec, za, zb, da, db, TransitionConfig(via=req.via)).clip
        return summary(generated(store, "transition", "transition", x, parents=[req.a, req.b], meta={"via": req.via}))

    @app.post("/api/compose", response_model=ItemSummary, tags=["edit"])
    def compose_(req: ComposeRequest, session: Sess):
        """One long clip through the segments' latents, joined by transitions (optionally holding each)."""
        hold = req.hold
        if isinstance(hold, list) and len(hold) != len(req.segments):
            raise HTTPException(422, f"hold has {len(hold)} flags for {len(req.segments)} segments")
        hold_list = hold if isinstance(hold, list) else [bool(hold)] * len(req.segments)
        codes = [latent_of(session.store, s, f"segment {i}") for i, s in enumerate(req.segments)]
        latents = [z for z, _ in codes]
        details = [d for _, d in codes]
        if req.via == "paper":
            x = compose(G, latents, hold_list, overlap=req.overlap, details=details)
        else:
            x, _ = compose_search(G, spec, latents, hold_list, details)
        return summary(generated(session.store, "compose", f"timeline of {len(latents)}", x, parents=list(req.segments),
                                 meta={"hold": hold_list, "overlap": req.overlap, "via": req.via}))

    # ---- results out ---------------------------------------------------------------------------

    @app.get("/api/results/{item_id}", response_model=ItemDetail, tags=["results"])
    async def result(item_id: str, session: Sess):
        """A clip or result: its latent (where it has one), frame count, rate, key frames."""
        item = session.store.get(item_id)
        return summary(item) | {"latent": None if item.z is None else [float(v) for v in item.z],
                                "detail": None if item.detail is None else item.detail.tolist()}

    @app.get("/api/results/{item_id}/bvh", tags=["results"], response_class=Response,
             responses={200: {"content": {"text/plain": {}}, "description": "BVH file"}})
    def result_bvh(item_id: str, session: Sess,
                   fps: float | None = Query(None, ge=MIN_EXPORT_FPS, le=MAX_EXPORT_FPS, allow_inf_nan=False,
                                             description="export frame rate (default: the item's)"),
                   token: str | None = Query(None, max_length=100, description="the session token, for a "
                                             "download link (which cannot send the X-DCMM-Token header)")):
        """Download a clip or result as BVH, optionally resampled (slerp) to ``fps``, at most
        MAX_EXPORT_FRAMES frames."""
        item = session.store.get(item_id)
        text = bvh_of(session.store, item, fps)
        safe = re.sub(r"[^A-Za-z0-9._-]+", "_", item.label).strip("_") or item.id
        return Response(text, media_type="text/plain; charset=utf-8",
                        headers={"Content-Disposition": f'attachment; filename="{safe}-{item.id}.bvh"'})

    if clean_foot_contacts is not None:
        @app.post("/api/results/{item_id}/cleanup", response_model=ItemSummary, tags=["edit"])
        def cleanup(item_id: str, session: Sess):
            """A copy with planted feet pinned (foot-contact clean-up with two-bone IK); it has no latent."""
            from dcmm.kinematics import local_to_values, motion_to_local

            item = session.store.get(item_id)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                if item.x is not None:  # a generated clip: the same decoding + clean-up as the CLI's --cleanup
                    motion = motion_of(item, cleanup=True, source=f"{item.label} (clean)")  # the keys win
                else:  # an uploaded motion, at its own frame rate
                    sk, fps = item.motion.skeleton, item.motion.fps
                    lrot, lpos = clean_foot_contacts(sk, *motion_to_local(item.motion), fps)
                    motion = Motion(skeleton=sk, frame_time=1.0 / fps, values=local_to_values(sk, lrot, lpos),
                                    source=f"{item.label} (clean)")
            new = session.store.add(Item(id=_new_id("r"), kind="cleanup", label=f"{item.label} (clean)", motion=motion,
                                 key_frames=list(item.key_frames), parents=[item.id],
                                 meta={"warnings": [str(w.message) for w in caught]}))
            return summary(new)

    return app


def pose_keys_of(spec, frames: int, req: PoseKeysRequest):
    """The request's keys as :class:`dcmm.posekeys.PoseKey` (times in seconds) and the output rate;
    InputError naming the key and the problem."""
    from dcmm.posekeys import PoseKey, check_times, rotations_from

    out_fps = req.out_fps or spec.fps
    keys = []
    for i, k in enumerate(req.keys):
        if (k.time is None) == (k.frame is None):
            raise InputError(f"key {i}: give either time (seconds) or frame (at fps), not {'both' if k.time else 'neither'}")
        t = k.time if k.time is not None else k.frame / (req.fps or out_fps)
        keys.append(PoseKey(time=float(t), lrot=rotations_from(spec, k.rotations, req.rotation, f"key {i}"),
                            root_pos=np.asarray(k.root_location, np.float64), label=k.label or f"key {i}"))
    check_times(spec, keys, frames)
    return keys, out_fps


def skeleton_response(spec, frames: int) -> SkeletonResponse:
    sk = spec.skeleton
    return SkeletonResponse(joint_names=list(sk.names), parents=[int(p) for p in sk.parents],
                            offsets=np.asarray(sk.offsets, float).tolist(), channels=[list(c) for c in sk.channels],
                            root=sk.names[spec.root], fps=spec.fps, clip_seconds=(frames - 1) / spec.fps)
