"""Clips placed in a DCC's world (the Blender add-on, :mod:`dcmm.blender`): a sampled clip that starts
where a pose stands, and a transition from the last poses of one take into the first poses of another.

Poses are :class:`dcmm.posekeys.PoseKey`: every joint's local rotation and the world position of the
model's root (cm, Y up). The generator starts each clip at x = z = 0, heading 0; both functions turn
it about the vertical and shift it on the ground (:func:`dcmm.posekeys.exact_pose_keys`).

The transition is the searched one of :mod:`dcmm.transition` (eq. (1) there) between A = the last T
poses ``a`` of the first take and B = the first T poses ``b`` of the second, both at the model's rate:
X (T frames) leaves A at frame T - 2 and enters B at frame 1 (the two matched frames at each end carry
pose and velocity; both seams inertialized), so the motion is ``a[:-2] ++ X ++ b[2:]``, with
X[0] = a[-2] and X[T-1] = b[1]. X is decoded at the output rate and warped so that its first frame
*is* a[-2] (root location and heading included) and its last frame b[1] (every joint, root height and
tilt; where it ends on the ground and its heading are the generator's). B then continues from there
turned by ``b_turn`` about the vertical and shifted by ``b_shift``: a B root at world p, heading h
goes to ``R_y(b_turn) p + b_shift``, heading ``h + b_turn``. A client that wants the seams on its
own frames samples ``a`` so that a[-2] falls on one (and b[1] likewise).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from dcmm.errors import InputError
from dcmm.features import FeatureSpec, encode
from dcmm.posekeys import PoseKey, _place, exact_pose_keys, local_pose
from dcmm.transition import TransitionConfig, search_transition
from dcmm.search.warp import WarpReport, root_state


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


def padded(poses: list[PoseKey], T: int, end: bool) -> list[PoseKey]:
    """The last (``end``: take A) or first (take B) T poses, held at A's first or B's last pose where
    fewer are given."""
    if not poses:
        raise InputError("a transition needs at least one pose of each take")
    if end:
        return [poses[0]] * max(0, T - len(poses)) + poses[-T:]
    return poses[:T] + [poses[-1]] * max(0, T - len(poses))


def clip_of(spec: FeatureSpec, poses: list[PoseKey]) -> np.ndarray:
    """The normalised clip (T, D) of poses at the model's frame rate."""
    pairs = [local_pose(spec, p) for p in poses]
    lrot, lpos = np.stack([r for r, _ in pairs]), np.stack([q for _, q in pairs])  # (T, J, 4), (T, J, 3)
    return encode(spec, lrot, lpos)[0].astype(np.float64)


@dataclass
class PoseTransition:
    """A transition from A's last pose to B's first, in A's world (module docstring)."""

    lrot: np.ndarray  # (F, J, 4) local rotations at ``fps``: frame 0 is a[-2], frame F - 1 is b[1]
    lpos: np.ndarray  # (F, J, 3) local translations
    fps: float
    report: WarpReport  # the warp through the two end poses
    key_error_deg: float  # the search's mean joint-angle error at its pinned frames (before inertialization)
    b_turn: float  # radians about the vertical that move B onto the transition's end
    b_shift: np.ndarray  # (3,) cm, then added (y is 0)


def transition_between(G, spec: FeatureSpec, a: list[PoseKey], b: list[PoseKey], out_fps: float | None = None,
                       cfg: TransitionConfig | None = None, cleanup: bool = False) -> PoseTransition:
    """The searched transition from the pose sequence ``a`` (its last poses) into ``b`` (its first),
    both at the model's frame rate, at ``out_fps`` (default: the model's rate)."""
    cfg = TransitionConfig() if cfg is None else cfg
    if cfg.via != "search":
        raise InputError(f"a transition between poses is searched (via 'search'); --via {cfg.via} needs latents")
    T = G.cfg.frames
    a, b = padded(a, T, end=True), padded(b, T, end=False)
    tr = search_transition(G, spec, clip_of(spec, a), clip_of(spec, b), replace(cfg, frames=None, leave=T - 2,
                                                                                enter=1, match=2))
    assert (tr.leave, tr.enter, len(tr.clip)) == (T - 2, 1, T)  # X[0] stands at a[-2], X[T-1] at b[1]
    fps = out_fps or spec.fps
    ends = [replace(a[T - 2], time=0.0, label="a[-2]"), replace(b[1], time=(T - 1) / spec.fps, label="b[1]")]
    lrot, lpos, frames, report = exact_pose_keys(spec, tr.clip, ends, fps, cleanup=cleanup, root_keys=[True, False])
    (yaw_x, _, g_x), (yaw_b, _, g_b) = (root_state(spec, r[None], p[None]) for r, p in
                                        [(lrot[frames[1]], lpos[frames[1]]), local_pose(spec, b[1])])
    turn = float(np.angle(np.exp(1j * (yaw_x[0] - yaw_b[0]))))
    shift = g_x[0] - Rotation.from_euler("Y", turn).apply(g_b[0])
    shift[1] = 0.0  # the warp pinned b[1]'s root height: only a move on the ground
    return PoseTransition(lrot=lrot[:frames[1] + 1], lpos=lpos[:frames[1] + 1], fps=fps, report=report,
                          key_error_deg=tr.key_error_deg, b_turn=turn, b_shift=shift)
