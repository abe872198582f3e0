"""Clips routes: BVH clips into the session's store, uploaded or opened from the data root."""
from __future__ import annotations

from pathlib import PurePosixPath

from fastapi import APIRouter, File, HTTPException, Query, UploadFile

from dcmm.server.dataroot import DataRoot, decode_text
from dcmm.server.items import add_motion, clip_response
from dcmm.server.limits import MAX_LIST
from dcmm.server.schemas import ClipResponse, DataListResponse, DataOpenRequest
from dcmm.server.state import EditorState, Ws

router = APIRouter(tags=["clips"])


@router.post("/api/clips", response_model=ClipResponse,
             responses={413: {"description": "file too large"}, 422: {"description": "bad BVH or skeleton"}})
def upload_clip(ws: Ws, file: UploadFile = File(description="a BVH file with the model's skeleton")):
    """Upload a BVH clip (the model's skeleton, at most the upload limit)."""
    limit = ws.limits.max_upload_bytes
    data_bytes = file.file.read(limit + 1)
    if len(data_bytes) > limit:
        raise HTTPException(413, f"upload is over the limit of {limit} bytes")
    name = file.filename or "upload.bvh"
    item = add_motion(ws.spec, ws.store, decode_text(data_bytes, name), name,
                      source=f"upload:{PurePosixPath(name).name}")
    return clip_response(ws.spec, item)


def data_root(state: EditorState) -> DataRoot:
    """The data root; 404 when the server has none."""
    if state.data is None:
        raise HTTPException(404, "no data root configured: start the server with --data FOLDER_OR_ZIP")
    return state.data


@router.get("/api/data/clips", response_model=DataListResponse)
def data_clips(ws: Ws, q: str | None = Query(None, max_length=200, description="case-insensitive substring filter"),
               offset: int = Query(0, ge=0, le=10_000_000), limit: int = Query(500, ge=1, le=MAX_LIST)):
    """BVH clips under the data root (``--data``), paths relative to it."""
    data = data_root(ws.state)
    entries = data.entries()
    if q:
        ql = q.lower()
        entries = [e for e in entries if ql in e[0].lower()]
    page = entries[offset:offset + limit]
    return {"root": str(data.path), "total": len(entries), "offset": offset,
            "clips": [{"path": p, "size": s} for p, s in page]}


@router.post("/api/data/open", response_model=ClipResponse,
             responses={403: {"description": "path outside the data root"}, 404: {"description": "no such clip"}})
def data_open(req: DataOpenRequest, ws: Ws):
    """Open a clip from the data root (paths must stay inside it)."""
    text = data_root(ws.state).read(req.path)
    return clip_response(ws.spec, add_motion(ws.spec, ws.store, text, req.path, source=f"data:{req.path}"))
