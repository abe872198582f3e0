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
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Annotated, Literal

import numpy as np
from fastapi import FastAPI, File, HTTPException, Query, Request, UploadFile
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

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
MAX_EXPORT_FPS = 240.0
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
    ordered: bool = Field(False, description="keys land at increasing frames in the order given (paper: any frames)")


class InterpolateRequest(_Strict):
    a: ItemId
    b: ItemId
    t: float = Field(ge=0.0, le=1.0, allow_inf_nan=False, description="0 gives a, 1 gives b")
    keep: bool = Field(False, description="keep in the session store; otherwise it lives among the last "
                                          "few interpolations only (slider previews)")


class TransitionRequest(_Strict):
    a: ItemId
    b: ItemId
    via: Literal["search", "paper"] = Field("search", description="search: a searched clip, seams inertialized "
                                                                  "(smooth); paper: frame t of G(z(s_t))")


class ComposeRequest(_Strict):
    segments: list[ItemId] = Field(min_length=1, max_length=MAX_SEGMENTS, description="result ids, in order")
    hold: bool | list[bool] | None = Field(None, description="play each segment's whole clip before its "
                                                             "transition (one flag, or one per segment)")
    overlap: int = Field(4, ge=0, le=29, description="frames crossfaded at each seam (via paper)")
    via: Literal["search", "paper"] = Field("search", description="transitions: searched and inertialized "
                                                                  "(smooth), or the paper's, crossfaded")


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


class Store:
    """Bounded, thread-safe: the newest ``capacity`` items, plus ``scratch`` slider previews."""

    def __init__(self, capacity: int, scratch: int = 32):
        self.capacity, self.scratch_capacity = capacity, scratch
        self._items: OrderedDict[str, Item] = OrderedDict()
        self._scratch: OrderedDict[str, Item] = OrderedDict()
        self._lock = threading.Lock()

    def add(self, item: Item, scratch: bool = False) -> Item:
        with self._lock:
            table, cap = (self._scratch, self.scratch_capacity) if scratch else (self._items, self.capacity)
            table[item.id] = item
            while len(table) > cap:
                table.popitem(last=False)
        return item

    def get(self, item_id: str) -> Item:
        with self._lock:
            item = self._items.get(item_id) or self._scratch.get(item_id)
        if item is None:
            raise HTTPException(404, f"no clip or result with id {item_id!r} (unknown, or dropped from the "
                                     f"session store, which keeps the last {self.capacity})")
        return item

    def list(self) -> list[Item]:
        with self._lock:
            return list(self._items.values())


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
                data = zf.read(info)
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
# Middleware: body size limit (before any parsing)


class BodyLimitMiddleware:
    """413 for a request whose Content-Length exceeds its limit (uploads get a larger one)."""

    def __init__(self, app, upload_bytes: int, json_bytes: int):
        self.app, self.upload_bytes, self.json_bytes = app, upload_bytes, json_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] in ("POST", "PUT", "PATCH"):
            limit = self.upload_bytes + 64 * 1024 if scope["path"] == "/api/clips" else self.json_bytes
            length = dict(scope.get("headers") or []).get(b"content-length")
            problem = None
            if length is not None:
                try:
                    if int(length) > limit:
                        problem = (413, f"request body of {int(length)} bytes is over the limit of {limit} bytes")
                except ValueError:
                    problem = (400, "invalid Content-Length header")
            if problem:
                await JSONResponse({"detail": problem[1]}, status_code=problem[0])(scope, receive, send)
                return
        await self.app(scope, receive, send)


# --------------------------------------------------------------------------------------------
# The app


def _finite(v: float | None) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def create_app(model_path: str | os.PathLike | None = None, data_root: str | os.PathLike | None = None, *,
               model=None, store_size: int = 200, max_upload_bytes: int = MAX_UPLOAD_BYTES,
               max_iter_limit: int = MAX_ITER, job_time_limit_s: float = 120.0, job_workers: int = 1,
               max_pending_jobs: int = 256, allowed_hosts: list[str] | None = None) -> FastAPI:
    """The editing API and editor page for one model.

    ``model_path``: a DCMM model file (default: the shipped model); ``model``: an already loaded
    :class:`dcmm.modelfile.LoadedModel` to use instead (tests share one; ``model_path`` then only
    names it). ``data_root``: a folder or a .zip whose BVH clips ``/api/data/*`` lists and opens
    (read in place, nothing outside it).
    ``max_iter_limit`` (at most 2000) and ``job_time_limit_s`` bound every search; ``job_workers``
    searches run at once, up to ``max_pending_jobs`` wait. ``allowed_hosts``: accepted Host headers
    (``dcmm serve`` passes the loopback names when it listens on loopback, against DNS rebinding).
    """
    from dcmm.edit import (Key, KeyObjective, SearchConfig, channel_weights, compose, interpolate, key_from_motion,
                           lerp_details, method_config, search_keys, slerp)
    from dcmm.transition import TransitionConfig, make_transition
    from dcmm.transition import compose as compose_search
    from dcmm.generate import clip_to_motion, generate, sample_latents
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

    store = Store(store_size)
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
    app.state.store, app.state.jobs, app.state.model = store, jobs, m
    app.add_middleware(BodyLimitMiddleware, upload_bytes=max_upload_bytes, json_bytes=MAX_JSON_BYTES)
    if allowed_hosts:
        from starlette.middleware.trustedhost import TrustedHostMiddleware

        app.add_middleware(TrustedHostMiddleware, allowed_hosts=allowed_hosts)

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

    def generated(kind: str, label: str, x: np.ndarray, z: np.ndarray | None = None, scratch: bool = False,
                  **extra) -> Item:
        item = Item(id=_new_id("r"), kind=kind, label=label, x=np.asarray(x, np.float32),
                    z=None if z is None else np.asarray(z, np.float64), **extra)
        return store.add(item, scratch=scratch)

    def bvh_of(item: Item, fps: float | None = None) -> str:
        if item.x is not None:
            if fps is None or abs(fps - spec.fps) < 1e-9:
                if item.bvh_text is None:
                    item.bvh_text = format_bvh(clip_to_motion(spec, item.x, source=item.label))
                return item.bvh_text
            return format_bvh(clip_to_motion(spec, item.x, fps, source=item.label))
        if fps is None or abs(fps - item.motion.fps) < 1e-6 * fps:
            if item.bvh_text is None:
                item.bvh_text = format_bvh(item.motion)
            return item.bvh_text
        from dcmm.kinematics import local_to_values, motion_to_local, resample_local

        lrot, lpos = resample_local(*motion_to_local(item.motion), item.motion.fps, fps)
        sk = item.motion.skeleton
        return format_bvh(Motion(skeleton=sk, frame_time=1.0 / fps, values=local_to_values(sk, lrot, lpos),
                                 source=item.label))

    def latent_of(item_id: str, what: str) -> tuple[np.ndarray, np.ndarray | None]:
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

    def make_key(i: int, k: KeySpec) -> Key:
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

    def add_motion(text: str, name: str, source: str) -> Item:
        motion = parse_bvh(text, source=name)  # BVHError -> 422
        spec.check_skeleton(motion.skeleton, name)  # SkeletonMismatchError -> 422
        if motion.num_frames < 1:
            raise HTTPException(422, f"{name}: the clip has no frames")
        label = PurePosixPath(name.replace("\\", "/").split("::")[-1]).name[:120] or "clip"
        return store.add(Item(id=_new_id("c"), kind="clip", label=label, motion=motion, source=source,
                              bvh_text=text))

    def clip_response(item: Item) -> dict:
        return summary(item) | {"source": item.source, "bvh": item.bvh_text}

    def run_job(job: Job, keys: list[Key], cfg: SearchConfig, parents: list[str]) -> None:
        if job.cancel.is_set():
            job.status, job.stop_reason, job.finished = "cancelled", "cancelled", time.monotonic()
            return
        job.status, job.started = "running", time.monotonic()

        def progress(iteration: int, best: float) -> bool:
            job.iteration, job.best_error = iteration, _finite(best)
            if job.cancel.is_set():
                job.stop_reason = "cancelled"
                return True
            if time.monotonic() - job.started > job.time_limit:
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
        item = generated("keypose", f"keypose {len(keys)} key{'s' if len(keys) != 1 else ''} seed {cfg.seed}",
                         r.clip, r.z, detail=r.detail, key_frames=[int(f) for f in r.key_frames], parents=parents,
                         meta={"error": _finite(r.error), "key_errors_deg": [_finite(e) for e in r.key_errors_deg],
                               "iterations": r.iterations, "evaluations": r.evaluations,
                               "seconds": r.seconds, "stop_reason": job.stop_reason,
                               "keys": [k.label for k in keys], "job_id": job.id})
        job.iteration, job.best_error = r.iterations, _finite(r.error)
        job.result_id, job.status, job.finished = item.id, "done", time.monotonic()

    def get_job(job_id: str) -> Job:
        with jobs_lock:
            job = jobs.get(job_id)
        if job is None:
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
                    "job_time_limit_s": job_time_limit_s, "store_size": store_size},
            data_root=str(data.path) if data else None, cleanup=clean_foot_contacts is not None)

    @app.get("/api/results", response_model=ResultsResponse, tags=["results"])
    async def list_results():
        """Every clip and result in the session store, oldest first."""
        return {"results": [summary(i) for i in store.list()]}

    @app.post("/api/sample", response_model=ResultsResponse, tags=["results"])
    def sample(req: SampleRequest):
        """``n`` random clips from the model (reproducible from ``seed``)."""
        z = sample_latents(req.n, N, req.seed).numpy()
        clips = generate(G, z)
        return {"results": [summary(generated("sample", f"sample {req.seed}.{i}", clips[i], z[i]))
                            for i in range(req.n)]}

    # ---- clips in ------------------------------------------------------------------------------

    @app.post("/api/clips", response_model=ClipResponse, tags=["clips"],
              responses={413: {"description": "file too large"}, 422: {"description": "bad BVH or skeleton"}})
    def upload_clip(file: UploadFile = File(description="a BVH file with the model's skeleton")):
        """Upload a BVH clip (the model's skeleton, at most the upload limit)."""
        data_bytes = file.file.read(max_upload_bytes + 1)
        if len(data_bytes) > max_upload_bytes:
            raise HTTPException(413, f"upload is over the limit of {max_upload_bytes} bytes")
        name = file.filename or "upload.bvh"
        item = add_motion(_decode_text(data_bytes, name), name, source=f"upload:{PurePosixPath(name).name}")
        return clip_response(item)

    @app.get("/api/data/clips", response_model=DataListResponse, tags=["clips"])
    def data_clips(q: str | None = Query(None, max_length=200, description="case-insensitive substring filter"),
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
    def data_open(req: DataOpenRequest):
        """Open a clip from the data root (paths must stay inside it)."""
        if data is None:
            raise HTTPException(404, "no data root configured: start the server with --data FOLDER_OR_ZIP")
        text = data.read(req.path)
        return clip_response(add_motion(text, req.path, source=f"data:{req.path}"))

    # ---- key-pose search jobs ----------------------------------------------------------------

    @app.post("/api/keypose", response_model=JobStatus, status_code=202, tags=["search"],
              responses={429: {"description": "too many searches waiting"}})
    def keypose(req: KeyposeRequest):
        """Start a key-pose search (CMA-ES); poll ``GET /api/jobs/{id}`` for progress and the result."""
        if req.max_iter > max_iter_limit:
            raise HTTPException(422, f"max_iter {req.max_iter} is over this server's limit of {max_iter_limit}")
        keys = [make_key(i, k) for i, k in enumerate(req.keys)]
        if req.ordered:
            try:  # refuse an order the keys cannot take now rather than fail the job later
                KeyObjective(G, keys, channel_weights(spec, req.weighting), 0.0, spec, ordered=True)
            except ValueError as e:
                raise HTTPException(422, str(e)) from None
        given = dict(popsize=req.popsize, sigma=req.sigma, restarts=req.restarts, refine_steps=req.refine_steps,
                     detail_steps=req.detail_steps, detail_weight=req.detail_weight)
        cfg = method_config(req.method, max_iter=req.max_iter, tol=req.tol, weighting=req.weighting, prior=req.prior,
                            ordered=req.ordered,
                            seed=req.seed, threads=1, **{k: v for k, v in given.items() if v is not None})
        job = Job(id=_new_id("j"), max_iter=cfg.budget, time_limit=job_time_limit_s)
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
        parents = list(dict.fromkeys(k.clip_id for k in req.keys))
        executor.submit(run_job, job, keys, cfg, parents)
        return job.to_json()

    @app.get("/api/jobs/{job_id}", response_model=JobStatus, tags=["search"])
    async def job_status(job_id: str, wait: float = Query(0.0, ge=0.0, le=30.0, allow_inf_nan=False,
                                                          description="long poll: wait up to this many seconds "
                                                                      "for the job to end before answering")):
        """A search's progress (iteration, best error) and, once done, its result id."""
        job = get_job(job_id)
        end = time.monotonic() + wait
        while job.active and time.monotonic() < end:
            await asyncio.sleep(0.05)
        return job.to_json()

    @app.post("/api/jobs/{job_id}/cancel", response_model=JobStatus, tags=["search"])
    async def job_cancel(job_id: str):
        """Stop a queued or running search (no result is kept). Cancelling a finished job changes nothing."""
        job = get_job(job_id)
        if job.active:
            job.cancel.set()
            if job.status == "queued":
                job.status, job.stop_reason, job.finished = "cancelled", "cancelled", time.monotonic()
        return job.to_json()

    # ---- latent-space edits ------------------------------------------------------------------

    @app.post("/api/interpolate", response_model=InterpolateResponse, tags=["edit"])
    def interpolate_(req: InterpolateRequest):
        """The clip of the latent ``slerp(a, b, t)``; includes its BVH (the slider preview needs no second call)."""
        (za, da), (zb, db) = latent_of(req.a, "a"), latent_of(req.b, "b")
        item = generated("interpolate", f"interp {req.t:.2f}", interpolate(G, za, zb, req.t, da, db),
                         slerp(za, zb, req.t), detail=lerp_details(G, da, db, req.t),
                         scratch=not req.keep, parents=[req.a, req.b], meta={"t": req.t})
        return summary(item) | {"bvh": bvh_of(item)}

    @app.post("/api/transition", response_model=ItemSummary, tags=["edit"])
    def transition_(req: TransitionRequest):
        """A transition clip that starts like ``a`` and ends like ``b`` (paper 4.3)."""
        (za, da), (zb, db) = latent_of(req.a, "a"), latent_of(req.b, "b")
        x = make_transition(G, spec, za, zb, da, db, TransitionConfig(via=req.via)).clip
        return summary(generated("transition", "transition", x, parents=[req.a, req.b], meta={"via": req.via}))

    @app.post("/api/compose", response_model=ItemSummary, tags=["edit"])
    def compose_(req: ComposeRequest):
        """One long clip through the segments' latents, joined by transitions (optionally holding each)."""
        hold = req.hold
        if isinstance(hold, list) and len(hold) != len(req.segments):
            raise HTTPException(422, f"hold has {len(hold)} flags for {len(req.segments)} segments")
        hold_list = hold if isinstance(hold, list) else [bool(hold)] * len(req.segments)
        codes = [latent_of(s, f"segment {i}") for i, s in enumerate(req.segments)]
        latents = [z for z, _ in codes]
        details = [d for _, d in codes]
        if req.via == "paper":
            x = compose(G, latents, hold_list, overlap=req.overlap, details=details)
        else:
            x, _ = compose_search(G, spec, latents, hold_list, details)
        return summary(generated("compose", f"timeline of {len(latents)}", x, parents=list(req.segments),
                                 meta={"hold": hold_list, "overlap": req.overlap, "via": req.via}))

    # ---- results out ---------------------------------------------------------------------------

    @app.get("/api/results/{item_id}", response_model=ItemDetail, tags=["results"])
    async def result(item_id: str):
        """A clip or result: its latent (where it has one), frame count, rate, key frames."""
        item = store.get(item_id)
        return summary(item) | {"latent": None if item.z is None else [float(v) for v in item.z],
                                "detail": None if item.detail is None else item.detail.tolist()}

    @app.get("/api/results/{item_id}/bvh", tags=["results"], response_class=Response,
             responses={200: {"content": {"text/plain": {}}, "description": "BVH file"}})
    def result_bvh(item_id: str, fps: float | None = Query(None, gt=0.0, le=MAX_EXPORT_FPS, allow_inf_nan=False,
                                                            description="export frame rate (default: the item's)")):
        """Download a clip or result as BVH, optionally resampled (slerp) to ``fps``."""
        item = store.get(item_id)
        text = bvh_of(item, fps)
        safe = re.sub(r"[^A-Za-z0-9._-]+", "_", item.label).strip("_") or item.id
        return Response(text, media_type="text/plain; charset=utf-8",
                        headers={"Content-Disposition": f'attachment; filename="{safe}-{item.id}.bvh"'})

    if clean_foot_contacts is not None:
        @app.post("/api/results/{item_id}/cleanup", response_model=ItemSummary, tags=["edit"])
        def cleanup(item_id: str):
            """A copy with planted feet pinned (foot-contact clean-up with two-bone IK); it has no latent."""
            from dcmm.generate import clip_to_motion
            from dcmm.kinematics import local_to_values, motion_to_local

            item = store.get(item_id)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                if item.x is not None:  # a generated clip: the same decoding + clean-up as the CLI's --cleanup
                    motion = clip_to_motion(spec, item.x, source=f"{item.label} (clean)", cleanup=True)
                else:  # an uploaded motion, at its own frame rate
                    sk, fps = item.motion.skeleton, item.motion.fps
                    lrot, lpos = clean_foot_contacts(sk, *motion_to_local(item.motion), fps)
                    motion = Motion(skeleton=sk, frame_time=1.0 / fps, values=local_to_values(sk, lrot, lpos),
                                    source=f"{item.label} (clean)")
            new = store.add(Item(id=_new_id("r"), kind="cleanup", label=f"{item.label} (clean)", motion=motion,
                                 key_frames=list(item.key_frames), parents=[item.id],
                                 meta={"warnings": [str(w.message) for w in caught]}))
            return summary(new)

    return app
