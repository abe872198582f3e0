"""Search routes: key-pose searches started as jobs (:mod:`dcmm.server.jobs`), their progress and
cancellation. Keys come from stored items (``POST /api/keypose``) or as raw poses from a DCC
(``POST /api/keypose/poses``, :mod:`dcmm.posekeys`)."""
from __future__ import annotations

import asyncio
import time
from functools import partial

import numpy as np
from fastapi import APIRouter, Query

from dcmm.search import (Key, SearchConfig, SearchResult, check_key_order, check_timed_keys, config_from_options, method_config,
                         search_keys)
from dcmm.errors import InputError
from dcmm.features import FeatureSpec
from dcmm.generate import local_to_motion
from dcmm.posekeys import (PoseKey, check_times, exact_pose_keys, rotations_from, search_budget, search_keys_of,
                           search_segments)
from dcmm.server.items import make_key, store_generated
from dcmm.server.jobs import Finish, Job, finite
from dcmm.server.schemas import JobStatus, KeyposeRequest, PoseKeysRequest
from dcmm.server.sessions import Item, new_id
from dcmm.server.state import Workspace, Ws
from dcmm.search.warp import exact_motion

router = APIRouter(tags=["search"])


def start_search(ws: Workspace, keys: list[Key], cfg: SearchConfig, finish: Finish, search=search_keys,
                 budget: int | None = None) -> JobStatus:
    """Queue ``search(G, spec, keys, cfg)`` (default :func:`dcmm.search.search_keys`) as a job of the
    caller's (429 when too many wait); ``budget``: the iterations it reports (default the config's)."""
    job = Job(id=new_id("j"), max_iter=cfg.budget if budget is None else budget,
              time_limit=ws.limits.job_time_limit_s, owner=ws.session)
    ws.state.jobs.submit(job, partial(search, ws.G, ws.spec, keys, cfg), cfg.tol, finish)
    return job.to_json()


# ---- keys from stored clips and results -------------------------------------------------------


def keypose_config(req: KeyposeRequest, decoder) -> SearchConfig:
    """The request's search settings: its method's, with every search field it gives on top."""
    return config_from_options(req.method, req.model_dump(exclude={"keys", "exact"}), decoder)


def store_keypose(spec: FeatureSpec, keys: list[Key], sources: list[dict], exact: bool, seed: int,
                  job: Job, r: SearchResult) -> Item:
    """Store a finished key-pose search as a result of the job's session (warped to meet ``keys``
    exactly in its BVH when ``exact``). Its meta names, per key in request order, where the key's
    pose came from (``key_sources``: clip id and frame), where it landed (``key_frames``) and what
    the warp did there (``warp.keys``), so that a client can show each key next to the result."""
    n = len(keys)
    parents = list(dict.fromkeys(s["clip_id"] for s in sources))
    warp = exact_motion(spec, r.clip, keys, r.key_frames)[1].to_json() if exact else None
    return store_generated(
        job.owner.store, "keypose", f"keypose {n} key{'s' if n != 1 else ''} seed {seed}", r.clip, r.z,
        detail=r.detail, key_frames=[int(f) for f in r.key_frames], parents=parents, warp_keys=keys if exact else None,
        meta={"error": finite(r.error), "key_errors_deg": [finite(e) for e in r.key_errors_deg],
              "iterations": r.iterations, "evaluations": r.evaluations, "seconds": r.seconds,
              "stop_reason": job.stop_reason, "keys": [k.label for k in keys], "key_sources": sources, "job_id": job.id, "warp": warp})


@router.post("/api/keypose", response_model=JobStatus, status_code=202,
             responses={429: {"description": "too many searches waiting"}})
def keypose(req: KeyposeRequest, ws: Ws):
    """Start a key-pose search; poll ``GET /api/jobs/{id}`` for progress and the result. The result's
    ``meta`` holds, per key in request order, ``key_sources[i]`` (``clip_id``, ``frame``: the pose it
    was taken from), its landed frame ``key_frames[i]`` and, with ``exact``, ``warp.keys[i]``: the
    warp's report there (``max_offset_deg``, the largest rotation offset; ``error_before_deg`` ->
    ``error_after_deg``, the mean pinned-rotation error before and after)."""
    ws.limits.check_max_iter(req.max_iter)
    keys = [make_key(ws.spec, ws.frames, ws.store, i, k) for i, k in enumerate(req.keys)]
    cfg = keypose_config(req, ws.G)
    check_timed_keys(keys, ws.spec.dim)  # two timed keys on one frame: 422 now, not one missed later
    if cfg.ordered:  # refuse an order the keys cannot take now rather than fail the job later
        check_key_order(keys, ws.frames)
    sources = [{"clip_id": k.clip_id, "frame": k.frame} for k in req.keys]
    return start_search(ws, keys, cfg, partial(store_keypose, ws.spec, keys, sources, req.exact, req.seed))


# ---- keys as raw poses (a DCC's keyframes) ------------------------------------------------------


def pose_keys_of(spec: FeatureSpec, frames: int, req: PoseKeysRequest) -> tuple[list[PoseKey], float]:
    """The request's keys as :class:`dcmm.posekeys.PoseKey` (times in seconds) and the output rate;
    InputError naming the key and the problem."""
    out_fps = req.out_fps or spec.fps
    keys = []
    for i, k in enumerate(req.keys):
        if (k.time is None) == (k.frame is None):
            raise InputError(f"key {i}: give either time (seconds) or frame (at fps), not "
                             f"{'neither' if k.time is None else 'both'}")
        t = k.time if k.time is not None else k.frame / (req.fps or out_fps)
        keys.append(PoseKey(time=float(t), lrot=rotations_from(spec, k.rotations, req.rotation, f"key {i}"),
                            root_pos=np.asarray(k.root_location, np.float64), label=k.label or f"key {i}"))
    check_times(spec, keys, frames, out_fps=out_fps)
    return keys, out_fps


def store_pose_keys(spec: FeatureSpec, pose_keys: list[PoseKey], out_fps: float, cleanup: bool, seed: int,
                    job: Job, r: SearchResult) -> Item:
    """Store a finished raw-pose search: placed at the first key and warped through every key at
    ``out_fps`` (:func:`dcmm.posekeys.exact_pose_keys`)."""
    lrot, lpos, frames, report = exact_pose_keys(spec, r.clip, pose_keys, out_fps, cleanup=cleanup)
    n = len(pose_keys)
    label = f"keyframes {n} key{'s' if n != 1 else ''} seed {seed}"
    return job.owner.store.add(Item(
        id=new_id("r"), kind="keyframes", label=label, motion=local_to_motion(spec, lrot, lpos, out_fps, label),
        z=None if r.z is None else np.asarray(r.z, np.float64), detail=r.detail, key_frames=frames,
        meta={"error": finite(r.error), "search_key_frames": [int(f) for f in r.key_frames],
              "stop_reason": job.stop_reason, "job_id": job.id, "warp": report.to_json()}))


@router.post("/api/keypose/poses", response_model=JobStatus, status_code=202,
             responses={422: {"description": "joints missing, times out of order or over too many segments"},
                        429: {"description": "too many searches waiting"}})
def keypose_poses(req: PoseKeysRequest, ws: Ws):
    """Search through keys given as raw poses (a DCC's keyframes: per key a time, every joint's local
    rotation, the root's location); poll ``GET /api/jobs/{id}``. The result's BVH, at ``out_fps``,
    starts where the first key stands (its root location and heading) and meets every key exactly
    (motion warping, :mod:`dcmm.posekeys`). Keys over more than one generated clip are searched in
    segments (one search each, counted in the job's iterations); such a result has no latent."""
    ws.limits.check_max_iter(req.max_iter)
    pose_keys, out_fps = pose_keys_of(ws.spec, ws.frames, req)  # InputError: 422
    keys = search_keys_of(ws.spec, pose_keys)
    cfg = method_config(req.method, max_iter=req.max_iter, seed=req.seed, ordered=True)
    return start_search(ws, keys, cfg, partial(store_pose_keys, ws.spec, pose_keys, out_fps, req.cleanup, req.seed),
                        search=search_segments, budget=search_budget(cfg, ws.frames, keys))


# ---- jobs -------------------------------------------------------------------------------------


@router.get("/api/jobs/{job_id}", response_model=JobStatus)
async def job_status(job_id: str, ws: Ws, wait: float = Query(0.0, ge=0.0, le=30.0, allow_inf_nan=False,
                                                             description="long poll: wait up to this many seconds "
                                                                         "for the job to end before answering")):
    """A search's progress (iteration, best error) and, once done, its result id."""
    job = ws.state.jobs.get(ws.session, job_id)
    end = time.monotonic() + wait
    while job.active and time.monotonic() < end:
        await asyncio.sleep(0.05)
    return job.to_json()


@router.post("/api/jobs/{job_id}/cancel", response_model=JobStatus)
async def job_cancel(job_id: str, ws: Ws):
    """Stop a queued or running search (no result is kept). Cancelling a finished job changes nothing."""
    job = ws.state.jobs.get(ws.session, job_id)
    job.stop()
    return job.to_json()
