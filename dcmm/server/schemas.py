"""Request and response models of the editing API (they are also its OpenAPI documentation).

Requests are strict (unknown fields are a 422); every number is bounded by the limits of
:mod:`dcmm.server.limits`. Responses describe the session store's items (:class:`ItemSummary`),
search jobs (:class:`JobStatus`) and the model (:class:`InfoResponse`, :class:`SkeletonResponse`).
"""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from dcmm.interpolation import FinishConfig
from dcmm.server.poses import PlacedSampleRequest, PoseSpec, TransitionPlacement, TransitionPosesRequest  # noqa: F401
from dcmm.server.searchfields import search_request_model
from dcmm.server.limits import (MAX_CLIP_SECONDS, MAX_EXPORT_FPS, MAX_EXPORT_FRAMES, MAX_FINISH_FRAMES, MAX_ITER, MAX_KEYS,
                                MAX_RESTARTS, MAX_SAMPLES, MAX_SEGMENTS, MIN_EXPORT_FPS, SEED_MAX)
from dcmm.server.sessions import TOKEN_HEADER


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


class KeyposeRequest(search_request_model(_Strict)):
    """The keys, then the search fields: ``method`` and every option of :mod:`dcmm.search.config`
    (derived by :mod:`dcmm.server.searchfields`), then what becomes of the result."""

    keys: list[KeySpec] = Field(min_length=1, max_length=MAX_KEYS)
    exact: bool = Field(True, description="the result's BVH is warped so that every key holds exactly (false: the "
                                          "generator's result as it is)")


class PoseKeySpec(PoseSpec):
    time: float | None = Field(None, ge=0.0, le=MAX_CLIP_SECONDS, allow_inf_nan=False,
                               description="seconds from the start of the generated clip (or give frame)")
    frame: float | None = Field(None, ge=0.0, le=MAX_EXPORT_FRAMES, allow_inf_nan=False,
                                description="or: frame number at the request's fps (may be fractional)")
    label: str = Field("", max_length=120)


class PoseKeysRequest(_Strict):
    keys: list[PoseKeySpec] = Field(min_length=1, max_length=MAX_KEYS,
                                    description="in increasing time order, the first at time 0; keys spread over "
                                                "more than one clip (GET /api/skeleton clip_seconds) are searched "
                                                "in segments joined with a continuous root, up to "
                                                "dcmm.posekeys.MAX_SEGMENTS segments")
    rotation: Literal["quaternion", "euler"] = Field("quaternion", description="quaternion: [x, y, z, w] "
                                                     "(scalar last); euler: degrees, intrinsic, in each joint's "
                                                     "BVH channel order (Zrotation Xrotation Yrotation: [z, x, y])")
    fps: float | None = Field(None, ge=MIN_EXPORT_FPS, le=MAX_EXPORT_FPS, allow_inf_nan=False,
                              description="rate that key frames are counted at (default: out_fps)")
    out_fps: float | None = Field(None, ge=MIN_EXPORT_FPS, le=MAX_EXPORT_FPS, allow_inf_nan=False,
                                  description="frame rate of the result's BVH (default: the model's); each key "
                                              "holds exactly at output frame round(time * out_fps)")
    seed: int = Field(0, ge=0, le=SEED_MAX)
    method: Literal["precise", "fast", "paper", "restarts", "refine", "gradient"] = "precise"
    max_iter: int = Field(300, ge=1, le=MAX_ITER, description="search budget (as for /api/keypose)")
    cleanup: bool = Field(False, description="foot-contact clean-up before the warp (the keys still win)")


class InterpolateRequest(_Strict):
    a: ItemId
    b: ItemId
    t: float = Field(ge=0.0, le=1.0, allow_inf_nan=False, description="0 gives a's latent, 1 b's")
    keep: bool = Field(False, description="keep in the session store; otherwise it lives among the last "
                                          "few interpolations only (slider previews)")
    edge: int = Field(FinishConfig.edge, ge=0, le=MAX_FINISH_FRAMES,
                      description="frames at each end of the generated clip replaced by extrapolation (0 = as generated)")
    smooth: float = Field(FinishConfig.smooth, ge=0.0, le=MAX_FINISH_FRAMES, allow_inf_nan=False,
                          description="std in frames of the low-pass on the clip (0 = none)")
    free_feet: bool = Field(False, description="leave planted feet as generated (default: pinned with leg IK)")

    def finish(self) -> FinishConfig:
        """How the interpolated clip is finished (dcmm.interpolation)."""
        return FinishConfig(edge=self.edge, smooth=self.smooth, pin_feet=not self.free_feet)


class TransitionRequest(_Strict):
    a: ItemId
    b: ItemId
    via: Literal["search", "paper"] = Field("search", description="search: a searched clip, low-passed, seams "
                                                                  "inertialized, feet pinned; paper: frame t of "
                                                                  "G(z(s_t))")


class ComposeRequest(_Strict):
    segments: list[ItemId] = Field(min_length=1, max_length=MAX_SEGMENTS, description="result ids, in order")
    hold: bool | list[bool] | None = Field(None, description="play each segment's whole clip before its "
                                                             "transition (one flag, or one per segment)")
    overlap: int = Field(4, ge=0, le=29, description="frames crossfaded at each seam (via paper)")
    via: Literal["search", "paper"] = Field("search", description="transitions: searched, inertialized, feet "
                                                                  "pinned (smooth), or the paper's, crossfaded")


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
    meta: dict = Field(default_factory=dict, description="what made the item; a keypose result: error, "
                       "key_errors_deg, keys (labels), key_sources ({clip_id, frame} per key, in request "
                       "order), warp (dcmm.search.warp.WarpReport: per key frame, max_offset_deg, "
                       "error_before_deg, error_after_deg; null when not exact)")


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


class PosesResponse(ItemSummary):
    bvh: str = Field(description="the clip as BVH at the request's out_fps")


class TransitionPosesResponse(PosesResponse, TransitionPlacement):
    pass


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


class SkeletonResponse(BaseModel):
    joint_names: list[str]
    parents: list[int] = Field(description="parent index of each joint (-1: the top joint)")
    offsets: list[list[float]] = Field(description="each joint's OFFSET from its parent (cm, Y up)")
    channels: list[list[str]] = Field(description="each joint's BVH channels, in file order")
    root: str = Field(description="the model's root joint: root_location of /api/keypose/poses is its position")
    fps: float = Field(description="the model's frame rate")
    clip_seconds: float = Field(description="how long one generated clip lasts (longer key spans are searched "
                                            "in segments)")


class SessionResponse(BaseModel):
    token: str = Field(description="send it as the X-DCMM-Token header of every other /api request")
    header: str = Field(TOKEN_HEADER, description="the header's name")
    store_bytes: int = Field(description="memory budget of this session's results; the oldest go first")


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
