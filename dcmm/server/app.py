"""FastAPI app for interactive editing: sampling, key-pose search jobs, interpolation, transitions,
timelines and BVH import/export, plus the editor page (``/``).

The app is put together here from the server's parts:

- :mod:`dcmm.server.schemas`: request and response models (the OpenAPI document);
- :mod:`dcmm.server.sessions`: the token contract, sessions and their byte-bounded stores of items;
- :mod:`dcmm.server.dataroot`: the data-root sandbox (``--data``);
- :mod:`dcmm.server.limits`: sizes, counts and rates, and the body-size middleware;
- :mod:`dcmm.server.jobs`: key-pose searches as jobs on a thread pool of their own;
- :mod:`dcmm.server.state`: the one object each route is given (server state and caller's session);
- :mod:`dcmm.server.routes`: thin route functions, one APIRouter per area;
- :mod:`dcmm.server.items`: stored items to and from the public API (keys, results, BVH);
- :mod:`dcmm.server.serve`: ``dcmm serve`` as a process (port, token file, uvicorn, clean-up).

Searches never run on the event loop; the other endpoints are plain ``def`` handlers, which FastAPI
runs in its worker threads (cheap ones are ``async``), so one slow request never blocks the others.

Bad input gives a 4xx JSON error ``{"detail": ...}``: 404 unknown ids, 403 data paths outside the
data root, 413 oversize bodies, 422 invalid requests, malformed BVH (the :class:`BVHError`
message), foreign skeletons (the :class:`SkeletonMismatchError` message) and any other
:class:`~dcmm.errors.DCMMError` of the public API, 429 a full job queue.
"""
from __future__ import annotations

import os
import secrets
import time
from collections.abc import Callable
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from dcmm.errors import DCMMError
from dcmm.modelfile import DEFAULT_MODEL, load_model
from dcmm.models import ModelKind
from dcmm.server.dataroot import DataRoot, _check_rel, _safe_rel, decode_text  # noqa: F401 (re-exported)
from dcmm.server.jobs import Job, JobQueue, run_job  # noqa: F401 (re-exported)
from dcmm.server.limits import (MAX_CLIP_SECONDS, MAX_DATA_FILE_BYTES, MAX_EXPORT_FPS, MAX_EXPORT_FRAMES,  # noqa: F401
                                MAX_ITER, MAX_JSON_BYTES, MAX_KEYS, MAX_LIST, MAX_RESTARTS, MAX_SAMPLES, MAX_SEGMENTS,
                                MAX_SESSIONS, MAX_UPLOAD_BYTES, MIN_EXPORT_FPS, SEED_MAX, STORE_BYTES,
                                BodyLimitMiddleware, ServerLimits)
from dcmm.server.routes import ROUTERS
from dcmm.server.routes.model import skeleton_response  # noqa: F401 (re-exported)
from dcmm.server.routes.search import pose_keys_of  # noqa: F401 (re-exported)
from dcmm.server.schemas import (ClipResponse, ComposeRequest, DataListResponse, DataOpenRequest,  # noqa: F401
                                 InfoResponse, InterpolateRequest, InterpolateResponse, ItemDetail, ItemSummary,
                                 JobStatus, KeyposeRequest, KeySpec, PoseKeySpec, PoseKeysRequest, ResultsResponse,
                                 SampleRequest, SessionResponse, SkeletonResponse, TransitionRequest)
from dcmm.server.sessions import (TOKEN_HEADER, ClientMiddleware, Item, Session, Sessions, Store,  # noqa: F401
                                  host_of, item_bytes, serve_hosts, token_file, write_token_file)
from dcmm.server.state import EditorState

STATIC_DIR = Path(__file__).parent / "static"
VENDOR_DIR = Path(__file__).resolve().parents[1] / "viewer" / "vendor"


def create_app(model_path: str | os.PathLike | None = None, data_root: str | os.PathLike | None = None, *,
               model=None, store_bytes: int = STORE_BYTES, max_sessions: int = MAX_SESSIONS,
               max_upload_bytes: int = MAX_UPLOAD_BYTES, max_iter_limit: int = MAX_ITER,
               job_time_limit_s: float = 120.0, job_workers: int = 1, max_pending_jobs: int = 256,
               allowed_hosts: list[str] | None = None, token: str | None = None,
               clock: Callable[[], float] = time.monotonic,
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
    ``X-DCMM-Token`` header. ``GET /api/session`` gives each editor page a token and a store of its own
    (``store_bytes``, at most ``max_sessions`` pages), for the master token only (the page has it from the
    URL ``dcmm serve`` prints): another user of the machine reaches a loopback port too.
    ``clock`` measures a job's time against its limit and ``on_progress(job)`` is called from the worker
    after every search iteration, before the cancel and time checks: tests use both to hold a job at
    a known iteration and move time on, so that no test depends on the machine's speed.
    """
    m = model if model is not None else load_model(model_path)
    if m.kind is not ModelKind.DCMM:
        raise ValueError(f"the editor needs a DCMM generator model, not a '{m.kind}' model")
    sessions = Sessions(token or secrets.token_urlsafe(24), store_bytes, max_sessions)
    state = EditorState(
        model=m, model_name=Path(model_path).name if model_path else (DEFAULT_MODEL.name if model is None else "model"),
        limits=ServerLimits(max_upload_bytes=max_upload_bytes, max_iter=max(1, min(int(max_iter_limit), MAX_ITER)),
                            job_time_limit_s=job_time_limit_s, store_bytes=store_bytes),
        sessions=sessions, jobs=JobQueue(job_workers, max_pending_jobs, clock, on_progress),
        data=DataRoot(data_root) if data_root is not None else None)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        state.jobs.shutdown()

    app = FastAPI(title="DCMM editor API", version="1",
                  description="Key-pose search, interpolation, transitions and timelines in the latent space "
                              "of a DCMM motion GAN. Errors are JSON `{\"detail\": ...}` with a 4xx status.",
                  docs_url=None, redoc_url=None, lifespan=lifespan)  # no CDN-loaded doc pages: offline
    app.state.editor = state
    app.state.sessions, app.state.jobs, app.state.model = sessions, state.jobs.jobs, m
    app.state.token = sessions.master.token
    app.add_middleware(BodyLimitMiddleware, upload_bytes=max_upload_bytes, json_bytes=MAX_JSON_BYTES)
    app.add_middleware(ClientMiddleware, sessions=sessions, allowed_hosts=allowed_hosts)  # outermost
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(DCMMError, input_error)  # BVHError, SkeletonMismatchError, InputError, ...
    app.add_api_route("/", editor_page, methods=["GET", "HEAD"], include_in_schema=False)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    app.mount("/vendor", StaticFiles(directory=VENDOR_DIR), name="vendor")
    for router in ROUTERS:
        app.include_router(router)
    return app


def editor_page():
    # No other site may frame the page (clickjacking: a page of its own over the editor's buttons).
    return FileResponse(STATIC_DIR / "editor.html", media_type="text/html",
                        headers={"X-Frame-Options": "DENY", "Content-Security-Policy": "frame-ancestors 'none'"})


def error_without_input(error: dict) -> dict:
    """A validation error as ``{loc, msg, type}``: where and what, without the offending value."""
    loc = [p if isinstance(p, int) else str(p)[:64] for p in error.get("loc", ())]  # a 300 KB key is not echoed
    msg = str(error.get("msg", "invalid value"))
    if error.get("type") == "finite_number" or "nan" in msg.lower().split():
        msg = "must be a finite number"
    return {"loc": loc, "msg": msg[:300], "type": str(error.get("type", "value_error"))}


async def validation_error(request: Request, exc: RequestValidationError):
    """422 naming each bad field and the problem, never echoing the value (NaN, Infinity or a
    200 MB string would not serialise or would be sent back whole)."""
    return JSONResponse({"detail": [error_without_input(e) for e in exc.errors()]}, status_code=422)


async def input_error(request: Request, exc: DCMMError):
    """422 with the message of a user error the public API raised (it names the input and the fix)."""
    return JSONResponse({"detail": str(exc)}, status_code=422)
