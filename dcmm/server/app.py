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
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
from fastapi import FastAPI, File, HTTPException, Query, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from dcmm.errors import InputError
from dcmm.features import SkeletonMismatchError
from dcmm.io.bvh import BVHError, Motion, format_bvh, parse_bvh
from dcmm.server.dataroot import DataRoot, _check_rel, _safe_rel  # noqa: F401 (re-exported)
from dcmm.server.dataroot import decode_text as _decode_text
from dcmm.server.limits import (MAX_CLIP_SECONDS, MAX_DATA_FILE_BYTES, MAX_EXPORT_FPS, MAX_EXPORT_FRAMES,  # noqa: F401
                                MAX_ITER, MAX_JSON_BYTES, MAX_KEYS, MAX_LIST, MAX_RESTARTS, MAX_SAMPLES, MAX_SEGMENTS,
                                MAX_SESSIONS, MAX_UPLOAD_BYTES, MIN_EXPORT_FPS, SEED_MAX, STORE_BYTES,
                                BodyLimitMiddleware)
from dcmm.server.schemas import (ClipResponse, ComposeRequest, DataListResponse, DataOpenRequest,  # noqa: F401
                                 InfoResponse, InterpolateRequest, InterpolateResponse, ItemDetail, ItemSummary,
                                 JobStatus, KeyposeRequest, KeySpec, PoseKeySpec, PoseKeysRequest, ResultsResponse,
                                 SampleRequest, SessionResponse, SkeletonResponse, TransitionRequest)
from dcmm.server.sessions import (TOKEN_HEADER, ClientMiddleware, Item, Sess, Session, Sessions, Store,  # noqa: F401
                                  host_of, item_bytes, serve_hosts, token_file, write_token_file)
from dcmm.server.sessions import new_id as _new_id

STATIC_DIR = Path(__file__).parent / "static"
VENDOR_DIR = Path(__file__).resolve().parents[1] / "viewer" / "vendor"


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
