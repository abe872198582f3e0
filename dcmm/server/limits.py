"""The server's limits: sizes, counts, rates and durations a request may ask for, and the middleware
that refuses an oversize body before anything parses it.

The module constants bound every request field (the request models in :mod:`dcmm.server.schemas`
use them, so they are also what ``/openapi.json`` documents); :class:`ServerLimits` holds the ones
that :func:`dcmm.server.app.create_app` lets a caller lower, and is what ``GET /api/info`` reports.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from fastapi import HTTPException
from fastapi.responses import JSONResponse

from dcmm.search.config import BUDGETS

MAX_UPLOAD_BYTES = 5 * 1024 * 1024  # BVH uploads
MAX_DATA_FILE_BYTES = 32 * 1024 * 1024  # clips opened from the data root
MAX_JSON_BYTES = 1024 * 1024  # any other request body
MAX_KEYS = 16
MAX_ITER = BUDGETS["max_iter"].most  # the search API's own bounds (dcmm.search.config)
MAX_RESTARTS = BUDGETS["restarts"].most
MAX_SAMPLES = 64
MAX_SEGMENTS = 16
MAX_FINISH_FRAMES = 10  # edge and low-pass std of an interpolation, frames (a clip is 30; bounds the filter)
MIN_EXPORT_FPS = 1.0
MAX_EXPORT_FPS = 240.0
MAX_CLIP_SECONDS = 600.0  # longest clip an upload or data-root file may last (10 minutes)
MAX_EXPORT_FRAMES = 36_000  # most frames one BVH download may have after resampling (2.5 min at 240 fps)
STORE_BYTES = 128 * 1024 * 1024  # memory budget of one session's results (arrays and BVH text)
MAX_SESSIONS = 16  # editor pages with a store of their own; the least recently used one goes first
MAX_LIST = 5000  # data-root entries per listing page
SEED_MAX = 2**32 - 1


@dataclass(frozen=True)
class ServerLimits:
    """The limits one app enforces (``create_app``'s arguments; the rest are module constants)."""

    max_upload_bytes: int = MAX_UPLOAD_BYTES  # largest BVH upload
    max_iter: int = MAX_ITER  # largest search budget a request may ask for (at most MAX_ITER)
    job_time_limit_s: float = 120.0  # a search stops (time_limit) after this long on the job clock
    store_bytes: int = STORE_BYTES  # memory budget of each session's store

    def to_json(self, token_header: str) -> dict:
        """The ``limits`` of ``GET /api/info``."""
        return {"max_keys": MAX_KEYS, "max_iter": self.max_iter, "max_restarts": MAX_RESTARTS,
                "max_samples": MAX_SAMPLES, "max_segments": MAX_SEGMENTS, "max_upload_bytes": self.max_upload_bytes,
                "job_time_limit_s": self.job_time_limit_s, "store_bytes": self.store_bytes,
                "max_clip_seconds": MAX_CLIP_SECONDS, "max_export_frames": MAX_EXPORT_FRAMES,
                "export_fps": [MIN_EXPORT_FPS, MAX_EXPORT_FPS], "token_header": token_header}

    def check_max_iter(self, max_iter: int) -> None:
        """422 for a search budget over this server's limit."""
        if max_iter > self.max_iter:
            raise HTTPException(422, f"max_iter {max_iter} is over this server's limit of {self.max_iter}")


def check_clip_seconds(name: str, num_frames: int, frame_time: float) -> None:
    """422 for a clip with no frames or one that lasts longer than MAX_CLIP_SECONDS."""
    if num_frames < 1:
        raise HTTPException(422, f"{name}: the clip has no frames")
    seconds = num_frames * frame_time
    if seconds > MAX_CLIP_SECONDS:
        raise HTTPException(422, f"{name}: {num_frames} frames of {frame_time:g} s last "
                                 f"{seconds:.0f} s, over this server's limit of {MAX_CLIP_SECONDS:.0f} s "
                                 "per clip (check the 'Frame Time:' line, or cut the clip)")


def check_export_frames(label: str, frames: int, own_fps: float, fps: float) -> None:
    """422 when ``frames`` at ``own_fps`` resampled to ``fps`` would be over MAX_EXPORT_FRAMES
    (checked before anything is allocated)."""
    out_frames = math.floor(frames / own_fps * fps) + 1
    if out_frames > MAX_EXPORT_FRAMES:
        raise HTTPException(422, f"{label} lasts {frames / own_fps:.1f} s: at {fps:g} fps that is "
                                 f"{out_frames} frames, over the export limit of {MAX_EXPORT_FRAMES}; "
                                 f"choose fps <= {math.floor(MAX_EXPORT_FRAMES * own_fps / frames)}")


# --------------------------------------------------------------------------------------------
# Body size, counted as the body arrives


async def send_json_error(send, status: int, detail: str) -> None:
    """Answer ``{"detail": detail}`` with ``status`` from ASGI middleware."""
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
                return await send_json_error(send, 400, "invalid Content-Length header")
            if int(length) > limit:
                return await send_json_error(send, 413, f"request body of {int(length)} bytes is over the limit "
                                                        f"of {limit} bytes")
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
            await send_json_error(send, 413, f"request body is over the limit of {limit} bytes (stopped reading "
                                             f"after {seen} bytes)")
