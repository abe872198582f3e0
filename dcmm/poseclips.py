"""Clips placed in a DCC's world (the Blender add-on, :mod:`dcmm.blender`): a sampled clip that starts
where a pose stands, and a transition from the last poses of one take into the first poses of another.

Poses are :class:`dcmm.posekeys.PoseKey`: every joint's local rotation and the world position of the
model's root (cm, Y up). The generator starts each clip at x = z = 0, heading 0; both functions turn
it about the vertical and shift it on the ground (:func:`dcmm.posekeys.exact_pose_keys`).

The transition is the searched one of :mod:`dcmm.transition` (eq. (1) there) between A = the last T
poses of the first take (at the model's rate) and B = the first T poses of the second: X leaves A at
frame T - 2 and enters B at frame 1, so X[1] stands at A's last pose and X[T - 2] at B's first. The
returned motion is X[1 .. T - 2] at the output rate, warped so that its first frame *is* A's last pose
(root location and heading included) and its last frame B's first pose (every joint, root height and
tilt; where it ends on the ground and its heading are the generator's). B then continues from there
turned by ``b_turn`` about the vertical and shifted by ``b_shift``: a B root at world p, heading h
goes to ``R_y(b_turn) p + b_shift``, heading ``h + b_turn``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dcmm.errors import InputError
from dcmm.features import FeatureSpec, encode
from dcmm.posekeys import PoseKey, _place, exact_pose_keys, local_pose
from dcmm.transition import TransitionConfig, search_transition
from dcmm.warp import WarpReport, root_state


def placed_clip(spec: FeatureSpec, x: np.ndarray, out_fps: float | None, start: PoseKey | None = None,
                cleanup: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """A clip (T, D) decoded at ``out_fps`` (foot clean-up optional) and placed so that its first frame
    stands at ``start``'s root ground position and heading (None: where the generator put it):
    (lrot (F, J, 4), lpos (F, J, 3), fps)."""
    from dcmm.generate import clip_to_local

    lrot, lpos, fps = clip_to_local(spec, x, out_fps, cleanup=cleanup)
    if start is not None:
        yaw, _, gpos = root_state(spec, *(a[None] for a in local_pose(spec, start)))
        _place(spec, lrot, lpos, 0, float(yaw[0]), gpos[0, [0, 2]])
    return lrot, lpos, fps


def poses_array(spec: FeatureSpec, poses: list[PoseKey]) -> tuple[np.ndarray, np.ndarray]:
    """(n, J, 4), (n, J, 3) local poses of a pose sequence."""
    pairs = [local_pose(spec, p) for p in poses]
    return np.stack([r for r, _ in pairs]), np.stack([p for _, p in pairs])


def clip_of_poses(spec: FeatureSpec, poses: list[PoseKey], fps: float, T: int, end: bool) -> np.ndarray:
    """The normalised clip (T, D) of a pose sequence at ``fps``, resampled to the model's rate from its
    last pose backwards (``end``: the sequence A ends with its last pose exactly) or from its first
    forwards (B), and padded to T frames by holding its first (A) or last (B) pose."""
    from dcmm.kinematics import resample_local

    if not poses:
        raise InputError("a transition needs at least one pose of each take")
    lrot, lpos = poses_array(spec, poses)
    if end:
        lrot, lpos = lrot[::-1], lpos[::-1]
    lrot, lpos = resample_local(lrot, lpos, fps, spec.fps)
    lrot, lpos = lrot[:T], lpos[:T]
    pad = T - len(lrot)
    lrot, lpos = (np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) for a in (lrot, lpos))
    if end:
        lrot, lpos = lrot[::-1], lpos[::-1]
    return encode(spec, np.ascontiguousarray(lrot), np.ascontiguousarray(lpos))[0].astype(np.float64)


@dataclass
class PoseTransition:
    """A transition from A's last pose to B's first, in A's world (module docstring)."""

    lrot: np.ndarray  # (F, J, 4) local rotations at ``fps``: frame 0 is A's last pose, frame F - 1 B's first
    lpos: np.ndarray  # (F, J, 3) local translations
    fps: float
    report: WarpReport  # the warp through the two end poses
    key_error_deg: float  # the search's mean joint-angle error at its pinned frames (before inertialization)
    b_turn: float  # radians about the vertical that move B onto the transition's end
    b_shift: np.ndarray  # (3,) cm, then added (y is 0)


def transition_between(G, spec: FeatureSpec, a: list[PoseKey], b: list[PoseKey], fps: float,
                       out_fps: float | None = None, cfg: TransitionConfig = TransitionConfig(),
                       cleanup: bool = False) -> PoseTransition:
    """The searched transition from the pose sequence ``a`` (its last poses) into ``b`` (its first),
    both at ``fps``, at ``out_fps`` (default: the model's rate)."""
    if cfg.via != "search":
        raise InputError(f"a transition between poses is searched (via 'search'); --via {cfg.via} needs latents")
    T = G.cfg.frames
    xa, xb = clip_of_poses(spec, a, fps, T, end=True), clip_of_poses(spec, b, fps, T, end=False)
    tr = search_transition(G, spec, xa, xb, TransitionConfig(method=cfg.method, seed=cfg.seed, feet=cfg.feet))
    assert (tr.leave, tr.enter) == (T - 2, 1), (tr.leave, tr.enter)  # X[1] at A's last frame, X[T-2] at B's first
    x = tr.clip[1:T - 1]
    ends = [PoseKey(time=0.0, lrot=a[-1].lrot, root_pos=a[-1].root_pos, label="A last"),
            PoseKey(time=(len(x) - 1) / spec.fps, lrot=b[0].lrot, root_pos=b[0].root_pos, label="B first")]
    lrot, lpos, frames, report = exact_pose_keys(spec, x, ends, out_fps or spec.fps, cleanup=cleanup,
                                                 root_keys=[True, False])
    (yaw_x, _, g_x), (yaw_b, _, g_b) = (root_state(spec, r[None], p[None]) for r, p in
                                        [(lrot[frames[1]], lpos[frames[1]]), local_pose(spec, b[0])])
    turn = float(np.angle(np.exp(1j * (yaw_x[0] - yaw_b[0]))))
    shift = g_x[0] - Rotation.from_euler("Y", turn).apply(g_b[0])
    shift[1] = 0.0  # the warp pinned B's root height: only a move on the ground
    return PoseTransition(lrot=lrot[:frames[1] + 1], lpos=lpos[:frames[1] + 1], fps=out_fps or spec.fps, report=report,
                          key_error_deg=tr.key_error_deg, b_turn=turn, b_shift=shift)
