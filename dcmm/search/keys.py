"""What a search is asked to meet: key poses (:class:`Key`, :func:`key_from_motion`) and the segments
of a timeline (:class:`Segment`: a latent to reach, or keys to contain).

A pose key is a normalised pose vector (D,) with an optional channel mask (a partial key) and an
optional frame (a timed key); a joint-position key is a joint and a world position in cm, in the
generated clip's own frame (root starting at x = z = 0, facing heading 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dcmm.errors import InputError
from dcmm.features import FeatureSpec


@dataclass
class Key:
    """One key: a pose (normalised pose vector, channels that count) or a joint position, and an
    optional frame. A joint-position key has ``pose=None``, ``joint`` and ``position`` (cm, in the
    generated clip's own frame: root starting at x = z = 0 facing heading 0)."""

    pose: np.ndarray | None  # (D,) normalised pose vector; None for a joint-position key
    mask: np.ndarray | None = None  # (D,) 0/1 or weights: partial keys; None = all channels
    frame: int | None = None  # timed key: must appear at this frame of the clip; None = any frame
    label: str = ""
    joint: str | None = None  # joint-position key: the joint's name
    position: np.ndarray | None = None  # joint-position key: target world position (3,)
    joints: list[str] | None = None  # partial key: the joints it pins (None: all, or those of ``mask``)
    local_rot: np.ndarray | None = None  # (J, 4) the source frame's local quaternions: the exact target of
    #                                      the warp (dcmm.search.warp), dropped channels included; None: decode ``pose``
    local_pos: np.ndarray | None = None  # (J, 3) the source frame's local translations (root height)
    group: str | None = None  # keys of one group (one source frame) may land on one frame when ordered


@dataclass
class Segment:
    """One segment of a timeline: a latent to reach, or key poses to contain."""

    z: np.ndarray | None = None  # (N,) latent: the segment's clip is reached through a transition
    detail: np.ndarray | None = None  # (C, T) the latent's detail code, if it has one
    keys: list[Key] = field(default_factory=list)  # key poses the segment's 3-second clip must contain


def skeleton_scale(spec: FeatureSpec, skeleton, lpos: np.ndarray | None = None) -> float:
    """The model's size over ``skeleton``'s (same joints): the ratio of their bone lengths below the root,
    the other's measured on its translations ``lpos`` (J, 3) where given (position channels win over OFFSET).

    A key's root position is multiplied by it, so that the hips of a taller performer, or of a rig in
    metres (100), stand at the model's height: the key's pose is its joint rotations, and the model's
    skeleton (its offsets) draws them. 1 for a take of the model's own performer."""
    from dcmm.features import _descendants

    below = _descendants(spec.skeleton.parents, spec.root)
    mine = float(np.linalg.norm(spec.skeleton.offsets[below], axis=1).sum())
    theirs = float(np.linalg.norm((skeleton.offsets if lpos is None else lpos)[below], axis=1).sum())
    return mine / theirs if theirs > 0 and mine > 0 else 1.0


def key_from_motion(spec: FeatureSpec, motion, frame: int, joints: list[str] | None = None,
                    target_frame: int | None = None, label: str | None = None) -> Key:
    """The pose at ``frame`` of a BVH motion (counted at the file's own rate) as a key.

    ``joints``: only these joints' channels count (partial key; "root" names the root segment).
    ``target_frame``: the key must appear at this frame of the generated clip (timed key).
    ``label``: how results and errors name the key (default ``SOURCE:FRAME``).
    """
    from dcmm.features import encode
    from dcmm.kinematics import integer_ratio, motion_to_local, resample_local

    # The joints and their parents must be the model's; the channels need not be (a key is its joints'
    # rotations and the root's translation: a Blender export's three channels a joint, or --rotations-only).
    spec.check_skeleton(motion.skeleton, motion.source, channels=False)
    if not 0 <= frame < motion.num_frames:
        raise InputError(f"{motion.source}: the file has no frames" if motion.num_frames == 0 else
                         f"{motion.source}: frame {frame} is outside 0..{motion.num_frames - 1}")
    lrot, lpos = motion_to_local(motion)
    lpos[:, spec.root] *= skeleton_scale(spec, motion.skeleton, lpos[frame])  # a taller rig's hips, at the model's size
    k = integer_ratio(motion.fps, spec.fps)
    if k:  # exact: the sampling phase that contains the frame
        idx, phase = frame // k, frame % k
    else:
        idx, phase = int(round(frame * spec.fps / motion.fps)), 0
    lr, lp = resample_local(lrot, lpos, motion.fps, spec.fps, phase=phase)
    x, _ = encode(spec, lr, lp)
    mask = spec.joint_mask(joints) if joints else None
    return Key(pose=x[min(idx, len(x) - 1)], mask=mask, frame=target_frame, label=label or f"{motion.source}:{frame}",
               joints=list(joints) if joints else None, local_rot=lrot[frame], local_pos=lpos[frame],
               group=f"{motion.source}:{frame}")
