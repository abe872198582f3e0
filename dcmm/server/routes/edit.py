"""Edit routes: latent-space edits of stored results (interpolation, transitions, timelines, paper
4.3) and the foot-contact clean-up of any clip or result."""
from __future__ import annotations

import warnings

from fastapi import APIRouter, HTTPException

from dcmm.cleanup import clean_motion
from dcmm.interpolation import interpolate
from dcmm.paths import lerp_details, slerp
from dcmm.timeline import compose
from dcmm.server.items import bvh_of, latent_of, motion_of, store_generated, summary
from dcmm.server.schemas import ComposeRequest, InterpolateRequest, InterpolateResponse, ItemSummary, \
    TransitionPosesResponse, TransitionRequest
from dcmm.server.sessions import Item, new_id
from dcmm.server.poses import TransitionPosesRequest, pose_transition
from dcmm.server.state import Ws, one_of_few
from dcmm.transition import TransitionConfig, make_transition
from dcmm.transition import compose as compose_search  # the searched timeline (dcmm.timeline.compose: the paper's)

router = APIRouter(tags=["edit"])


@router.post("/api/interpolate", response_model=InterpolateResponse)
def interpolate_(req: InterpolateRequest, ws: Ws):
    """The clip of the latent ``slerp(a, b, t)``, finished as transitions are (edges extrapolated,
    low-passed, feet pinned: :mod:`dcmm.interpolation`); includes its BVH (the slider preview needs no
    second call)."""
    (za, da), (zb, db) = latent_of(ws.store, req.a, "a"), latent_of(ws.store, req.b, "b")
    clip = interpolate(ws.G, ws.spec, za, zb, req.t, da, db, req.finish())
    item = store_generated(ws.store, "interpolate", f"interp {req.t:.2f}", clip,
                           slerp(za, zb, req.t), detail=lerp_details(ws.G, da, db, req.t),
                           scratch=not req.keep, parents=[req.a, req.b], meta={"t": req.t})
    return summary(ws.spec, item) | {"bvh": bvh_of(ws.spec, ws.store, item)}


@router.post("/api/transition", response_model=ItemSummary)
def transition_(req: TransitionRequest, ws: Ws):
    """A transition clip that starts like ``a`` and ends like ``b`` (paper 4.3)."""
    (za, da), (zb, db) = latent_of(ws.store, req.a, "a"), latent_of(ws.store, req.b, "b")
    with one_of_few(ws.state):
        x = make_transition(ws.G, ws.spec, za, zb, da, db, TransitionConfig(via=req.via)).clip
    item = store_generated(ws.store, "transition", "transition", x, parents=[req.a, req.b], meta={"via": req.via})
    return summary(ws.spec, item)


@router.post("/api/transition/poses", response_model=TransitionPosesResponse,
             responses={422: {"description": "joints missing or a bad pose"},
                        429: {"description": "two transitions or timelines are being made already"}})
def transition_poses(req: TransitionPosesRequest, ws: Ws):
    """The searched transition (dcmm.transition) from the last poses of one take into the first poses
    of another, as BVH at ``out_fps``: its first frame is ``a[-2]`` (placed there), its last frame
    ``b[1]`` (every joint; on the ground where the motion took it), and the answer says how to turn
    and move ``b`` to go on from there (:mod:`dcmm.poseclips`)."""
    with one_of_few(ws.state):
        motion, meta = pose_transition(ws.G, ws.spec, req)  # InputError: 422
    item = ws.store.add(Item(id=new_id("r"), kind="transition", label="transition", motion=motion, meta=meta))
    return summary(ws.spec, item) | {"bvh": bvh_of(ws.spec, ws.store, item), "b_turn_deg": meta["b_turn_deg"],
                                     "b_shift": meta["b_shift"]}


@router.post("/api/compose", response_model=ItemSummary)
def compose_(req: ComposeRequest, ws: Ws):
    """One long clip through the segments' latents, joined by transitions (optionally holding each)."""
    hold = req.hold
    if isinstance(hold, list) and len(hold) != len(req.segments):
        raise HTTPException(422, f"hold has {len(hold)} flags for {len(req.segments)} segments")
    hold_list = hold if isinstance(hold, list) else [bool(hold)] * len(req.segments)
    codes = [latent_of(ws.store, s, f"segment {i}") for i, s in enumerate(req.segments)]
    latents, details = [z for z, _ in codes], [d for _, d in codes]
    with one_of_few(ws.state):
        if req.via == "paper":
            x = compose(ws.G, latents, hold_list, overlap=req.overlap, details=details)
        else:
            x, _ = compose_search(ws.G, ws.spec, latents, hold_list, details)
    item = store_generated(ws.store, "compose", f"timeline of {len(latents)}", x, parents=list(req.segments),
                           meta={"hold": hold_list, "overlap": req.overlap, "via": req.via})
    return summary(ws.spec, item)


@router.post("/api/results/{item_id}/cleanup", response_model=ItemSummary)
def cleanup(item_id: str, ws: Ws):
    """A copy with planted feet pinned (foot-contact clean-up with two-bone IK); it has no latent."""
    item = ws.store.get(item_id)
    label = f"{item.label} (clean)"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if item.x is not None:  # a generated clip: the same decoding + clean-up as the CLI's --cleanup
            motion = motion_of(ws.spec, item, cleanup=True, source=label)  # the keys win
        else:  # an uploaded motion, at its own frame rate
            motion = clean_motion(item.motion, source=label)
    new = ws.store.add(Item(id=new_id("r"), kind="cleanup", label=label, motion=motion,
                            key_frames=list(item.key_frames), parents=[item.id],
                            meta={"warnings": [str(w.message) for w in caught]}))
    return summary(ws.spec, new)
