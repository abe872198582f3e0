"""Results routes: the session's clips and results, new samples, and each item as JSON or BVH."""
from __future__ import annotations

import re

from fastapi import APIRouter, Query
from fastapi.responses import Response

from dcmm.generate import generate, sample_latents
from dcmm.server.items import bvh_of, store_generated, summary
from dcmm.server.limits import MAX_EXPORT_FPS, MIN_EXPORT_FPS
from dcmm.server.poses import PlacedSampleRequest, placed_sample
from dcmm.server.schemas import ItemDetail, PosesResponse, ResultsResponse, SampleRequest
from dcmm.server.sessions import Item, new_id
from dcmm.server.state import Ws

router = APIRouter(tags=["results"])


@router.get("/api/results", response_model=ResultsResponse)
async def list_results(ws: Ws):
    """Every clip and result in this session's store, oldest first."""
    return {"results": [summary(ws.spec, i) for i in ws.store.list()]}


@router.post("/api/sample", response_model=ResultsResponse)
def sample(req: SampleRequest, ws: Ws):
    """``n`` random clips from the model (reproducible from ``seed``)."""
    z = sample_latents(req.n, ws.state.model.latent_dim, req.seed).numpy()
    clips = generate(ws.G, z)
    items = [store_generated(ws.store, "sample", f"sample {req.seed}.{i}", clips[i], z[i]) for i in range(req.n)]
    return {"results": [summary(ws.spec, item) for item in items]}


@router.post("/api/sample/placed", response_model=PosesResponse,
             responses={422: {"description": "joints missing or a bad pose"}})
def sample_placed(req: PlacedSampleRequest, ws: Ws):
    """The seed's first random clip as BVH at ``out_fps``, its first frame standing at ``start``'s root
    ground position and heading (a DCC's character where it is now)."""
    z, motion = placed_sample(ws.G, ws.spec, ws.state.model.latent_dim, req)  # InputError: 422
    item = ws.store.add(Item(id=new_id("r"), kind="sample", label=motion.source, motion=motion, z=z))
    return summary(ws.spec, item) | {"bvh": bvh_of(ws.spec, ws.store, item)}


@router.get("/api/results/{item_id}", response_model=ItemDetail)
async def result(item_id: str, ws: Ws):
    """A clip or result: its latent (where it has one), frame count, rate, key frames."""
    item = ws.store.get(item_id)
    return summary(ws.spec, item) | {"latent": None if item.z is None else [float(v) for v in item.z],
                                     "detail": None if item.detail is None else item.detail.tolist()}


@router.get("/api/results/{item_id}/bvh", response_class=Response,
            responses={200: {"content": {"text/plain": {}}, "description": "BVH file"}})
def result_bvh(item_id: str, ws: Ws,
               fps: float | None = Query(None, ge=MIN_EXPORT_FPS, le=MAX_EXPORT_FPS, allow_inf_nan=False,
                                         description="export frame rate (default: the item's)"),
               token: str | None = Query(None, max_length=100, description="the session token, for a "
                                         "download link (which cannot send the X-DCMM-Token header)")):
    """Download a clip or result as BVH, optionally resampled (slerp) to ``fps``, at most
    MAX_EXPORT_FRAMES frames."""
    item = ws.store.get(item_id)
    text = bvh_of(ws.spec, ws.store, item, fps)
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", item.label).strip("_") or item.id
    return Response(text, media_type="text/plain; charset=utf-8",
                    headers={"Content-Disposition": f'attachment; filename="{safe}-{item.id}.bvh"'})
