"""Model routes: what a client needs to know about the model before it sends anything."""
from __future__ import annotations

import numpy as np
from fastapi import APIRouter

from dcmm.features import FeatureSpec
from dcmm.server.schemas import InfoResponse, SkeletonResponse
from dcmm.server.sessions import TOKEN_HEADER
from dcmm.server.state import State, Ws

router = APIRouter(tags=["model"])


# Cheap handlers are ``async``: they answer on the event loop without a worker-thread hop.
@router.get("/api/info", response_model=InfoResponse)
async def info(state: State):
    """Facts about the model: latent size, frame rate, clip length, channel and joint names, limits."""
    m, spec = state.model, state.spec
    return InfoResponse(
        latent_dim=m.latent_dim, fps=spec.fps, frames=state.frames, channel_names=spec.names,
        joint_names=list(spec.skeleton.names), rotation=spec.rotation, model=state.model_name,
        model_info={k: v for k, v in m.info.items() if k in ("steps", "ema")},
        limits=state.limits.to_json(TOKEN_HEADER), data_root=str(state.data.path) if state.data else None,
        cleanup=True)  # dcmm.cleanup ships with the package: POST /api/results/{id}/cleanup always exists


@router.get("/api/skeleton", response_model=SkeletonResponse)
async def skeleton(ws: Ws):
    """The model's skeleton (what a DCC client checks its bones against and measures its scale by)."""
    return skeleton_response(ws.spec, ws.frames)


def skeleton_response(spec: FeatureSpec, frames: int) -> SkeletonResponse:
    """The skeleton of ``spec`` and the length of a generated clip of ``frames`` frames."""
    sk = spec.skeleton
    return SkeletonResponse(joint_names=list(sk.names), parents=[int(p) for p in sk.parents],
                            offsets=np.asarray(sk.offsets, float).tolist(), channels=[list(c) for c in sk.channels],
                            root=sk.names[spec.root], fps=spec.fps, clip_seconds=(frames - 1) / spec.fps)
