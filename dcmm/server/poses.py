"""Requests that carry raw poses (a DCC client such as the Blender add-on): the pose model, a sampled
clip placed at a pose (``POST /api/sample/placed``) and a transition between two pose sequences
(``POST /api/transition/poses``). Each handler in :mod:`dcmm.server.app` calls one function here;
the motion work is :mod:`dcmm.poseclips`'s.
"""
from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dcmm.errors import InputError

SEED_MAX = 2**32 - 1
MIN_FPS, MAX_FPS = 1.0, 240.0  # the export rates of app.py
MAX_POSES = 64  # poses per take of a transition (one clip's worth, 30 at the model's 10 fps, is used)

Finite = Annotated[float, Field(allow_inf_nan=False)]
MAX_ROOT_CM = 1e5  # a kilometre from the world's origin, as a position key's target (dcmm.search.parse)
Position = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_ROOT_CM, le=MAX_ROOT_CM)]
RotationFormat = Literal["quaternion", "euler"]
ROTATION_DOC = ("quaternion: [x, y, z, w] (scalar last); euler: degrees, intrinsic, in each joint's BVH channel "
                "order (Zrotation Xrotation Yrotation: [z, x, y])")


class PoseSpec(BaseModel):
    """One pose of the model's skeleton in the client's world."""

    model_config = ConfigDict(extra="forbid")
    rotations: dict[Annotated[str, Field(max_length=128)], list[Finite]] = Field(
        max_length=256, description="every joint's local rotation, by joint name: quaternion [x, y, z, w] or Euler "
                                    "degrees in the joint's BVH channel order (see rotation); joints above the "
                                    "model's root (a fixed top joint) are not used")
    root_location: list[Position] = Field(min_length=3, max_length=3,
                                          description="world position of the model's root joint (GET /api/skeleton "
                                                      "root; cm, Y up, as in the model's BVH; within +/-1e5)")


class PlacedSampleRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    seed: int = Field(0, ge=0, le=SEED_MAX, description="random seed: the clip is the first of POST /api/sample "
                                                        "with this seed")
    start: PoseSpec | None = Field(None, description="the clip's first frame stands at this pose's root ground "
                                                     "position (x, z) and heading; null: at x = z = 0, heading 0")
    rotation: RotationFormat = Field("quaternion", description=ROTATION_DOC)
    out_fps: float | None = Field(None, ge=MIN_FPS, le=MAX_FPS, allow_inf_nan=False,
                                  description="frame rate of the BVH (default: the model's)")
    cleanup: bool = Field(False, description="foot-contact clean-up (planted feet pinned)")


class TransitionPosesRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    a: list[PoseSpec] = Field(min_length=1, max_length=MAX_POSES,
                              description="the last poses of the take to leave, oldest first, at the model's frame "
                                          "rate (GET /api/skeleton fps): one clip's worth is used (fewer are held "
                                          "at the first); the transition starts AT a[-2] (a[-1] gives the "
                                          "velocity) and replaces what follows it")
    b: list[PoseSpec] = Field(min_length=1, max_length=MAX_POSES,
                              description="the first poses of the take to enter, at the model's frame rate (fewer "
                                          "are held at the last); the transition ends AT b[1], and b goes on "
                                          "from b[2] (moved by b_turn_deg and b_shift)")
    rotation: RotationFormat = Field("quaternion", description=ROTATION_DOC)
    out_fps: float | None = Field(None, ge=MIN_FPS, le=MAX_FPS, allow_inf_nan=False,
                                  description="frame rate of the transition's BVH (default: the model's)")
    method: Literal["precise", "fast", "paper", "restarts", "refine", "gradient"] = Field(
        "fast", description="the key-pose search method of the searched transition (dcmm.transition: fast "
                            "measured smoother than precise)")
    seed: int = Field(0, ge=0, le=SEED_MAX)
    cleanup: bool = Field(False, description="foot-contact clean-up before the warp (the end poses still hold)")


def pose_of(spec, p: PoseSpec, fmt: str, what: str, time: float = 0.0):
    """A :class:`dcmm.posekeys.PoseKey` from a request's pose (InputError naming ``what``)."""
    from dcmm.posekeys import PoseKey, rotations_from

    return PoseKey(time=time, lrot=rotations_from(spec, p.rotations, fmt, what),
                   root_pos=np.asarray(p.root_location, np.float64), label=what)


def placed_sample(G, spec, latent_dim: int, req: PlacedSampleRequest):
    """(z (N,), BVH Motion at ``req.out_fps``) of the seed's first sample, placed at ``req.start``."""
    from dcmm.generate import generate, local_to_motion, sample_latents
    from dcmm.poseclips import placed_clip

    start = None if req.start is None else pose_of(spec, req.start, req.rotation, "start")
    z = sample_latents(1, latent_dim, req.seed).numpy()
    lrot, lpos, fps = placed_clip(spec, generate(G, z)[0], req.out_fps, start, req.cleanup)
    return z[0], local_to_motion(spec, lrot, lpos, fps, f"sample {req.seed}.0")


def pose_transition(G, spec, req: TransitionPosesRequest):
    """(BVH Motion at ``req.out_fps``, meta) of the searched transition from ``req.a[-2]`` into
    ``req.b[1]``; meta says how to move B onto its end (``b_turn_deg``, ``b_shift``) and how
    well the ends are met (``warp``)."""
    from dcmm.generate import local_to_motion
    from dcmm.poseclips import transition_between
    from dcmm.transition import TransitionConfig

    a = [pose_of(spec, p, req.rotation, f"a[{i}]") for i, p in enumerate(req.a)]
    b = [pose_of(spec, p, req.rotation, f"b[{i}]") for i, p in enumerate(req.b)]
    tr = transition_between(G, spec, a, b, req.out_fps, TransitionConfig(method=req.method, seed=req.seed),
                            cleanup=req.cleanup)
    meta = {"b_turn_deg": float(np.degrees(tr.b_turn)), "b_shift": [float(v) for v in tr.b_shift],
            "search_error_deg": tr.key_error_deg, "warp": tr.report.to_json(), "method": req.method}
    return local_to_motion(spec, tr.lrot, tr.lpos, tr.fps, "transition"), meta


class TransitionPlacement(BaseModel):
    """Where B goes after a transition between poses (fields of POST /api/transition/poses' answer)."""

    b_turn_deg: float = Field(description="turn B about the vertical (Y) by this many degrees: a B root at world p "
                                          "with heading h goes to R_y(b_turn) p + b_shift, heading h + b_turn, and "
                                          "b[1] then stands on the transition's last frame")
    b_shift: list[float] = Field(description="cm (x, y, z; y is 0) added after the turn")

