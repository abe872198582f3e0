"""Store items and the public API: clips in (BVH checked and stored), keys out of items, results
stored, items decoded to BVH. Each function takes the model's feature spec and a session's
:class:`~dcmm.server.sessions.Store`; the route functions call them, and they call the same
public functions as the CLI (:mod:`dcmm.search`, :mod:`dcmm.generate`, :mod:`dcmm.search.warp`,
:mod:`dcmm.kinematics`).
"""
from __future__ import annotations

from pathlib import PurePosixPath

import numpy as np
from fastapi import HTTPException

from dcmm.search import Key, key_from_motion
from dcmm.features import FeatureSpec
from dcmm.generate import clip_to_motion
from dcmm.io.bvh import Motion, format_bvh, parse_bvh
from dcmm.kinematics import resample_motion
from dcmm.server.limits import check_clip_seconds, check_export_frames
from dcmm.server.schemas import KeySpec
from dcmm.server.sessions import Item, Store, new_id
from dcmm.search.warp import exact_motion


def summary(spec: FeatureSpec, item: Item) -> dict:
    """The :class:`~dcmm.server.schemas.ItemSummary` fields of an item."""
    frames, fps = (len(item.x), spec.fps) if item.x is not None else (item.motion.num_frames, item.motion.fps)
    return dict(id=item.id, kind=item.kind, label=item.label, frames=frames, fps=fps,
                has_latent=item.z is not None, key_frames=item.key_frames, parents=item.parents,
                meta=item.meta)


def clip_response(spec: FeatureSpec, item: Item) -> dict:
    """The :class:`~dcmm.server.schemas.ClipResponse` of a stored clip (its BVH text included)."""
    return summary(spec, item) | {"source": item.source, "bvh": item.bvh_text}


def store_generated(store: Store, kind: str, label: str, x: np.ndarray, z: np.ndarray | None = None,
                    scratch: bool = False, **extra) -> Item:
    """Store a generated clip (T, D) with its latent, where it has one, as a new result."""
    item = Item(id=new_id("r"), kind=kind, label=label, x=np.asarray(x, np.float32),
                z=None if z is None else np.asarray(z, np.float64), **extra)
    return store.add(item, scratch=scratch)


def add_motion(spec: FeatureSpec, store: Store, text: str, name: str, source: str) -> Item:
    """Parse and check a BVH clip, then store it (nothing is stored when a check fails)."""
    motion = parse_bvh(text, source=name)  # BVHError -> 422
    spec.check_skeleton(motion.skeleton, name, channels=False)  # its joints, any channels (as keys); else 422
    check_clip_seconds(name, motion.num_frames, motion.frame_time)
    label = PurePosixPath(name.replace("\\", "/").split("::")[-1]).name[:120] or "clip"
    return store.add(Item(id=new_id("c"), kind="clip", label=label, motion=motion, source=source, bvh_text=text))


def latent_of(store: Store, item_id: str, what: str) -> tuple[np.ndarray, np.ndarray | None]:
    """(z, detail code or None) of an item; 422 for an item without a latent."""
    item = store.get(item_id)
    if item.z is None:
        raise HTTPException(422, f"{what} {item_id!r} ({item.kind}) has no latent: only samples, key-pose "
                                 "results and kept interpolations can be interpolated or joined; run a "
                                 "key-pose search on a clip to get one")
    return item.z, item.detail


def make_key(spec: FeatureSpec, frames: int, store: Store, i: int, k: KeySpec) -> Key:
    """Key ``i`` of a request: the pose at ``k.frame`` of a stored clip or result (at the item's own
    rate), timed at ``k.target_frame`` of a generated clip of ``frames`` frames; 422 naming the key."""
    item = store.get(k.clip_id)
    if k.target_frame is not None and k.target_frame >= frames:
        raise HTTPException(422, f"key {i}: target_frame {k.target_frame} is outside the generated clip "
                                 f"(0..{frames - 1})")
    label = f"{item.label}:{k.frame}"
    own_frames = len(item.x) if item.x is not None else item.motion.num_frames
    if k.frame >= own_frames:
        raise HTTPException(422, f"key {i}: frame {k.frame} is outside {item.id} (0..{own_frames - 1})")
    if item.x is None:  # a BVH clip: its frame at its own rate, exactly (dcmm.search.key_from_motion)
        return key_from_motion(spec, item.motion, k.frame, k.joints, k.target_frame, label=label)
    joints = list(k.joints) if k.joints else None
    return Key(pose=np.asarray(item.x[k.frame], np.float64), mask=spec.joint_mask(joints) if joints else None,
               frame=k.target_frame, label=label, joints=joints)


def motion_of(spec: FeatureSpec, item: Item, fps: float | None = None, cleanup: bool = False,
              source: str | None = None) -> Motion:
    """A generated item decoded (clean-up, resampling), warped to meet its keys where it has them."""
    source = source or item.label
    if item.warp_keys is None:
        return clip_to_motion(spec, item.x, fps, source=source, cleanup=cleanup)
    return exact_motion(spec, item.x, item.warp_keys, item.key_frames, fps, cleanup, source=source)[0]


def bvh_of(spec: FeatureSpec, store: Store, item: Item, fps: float | None = None) -> str:
    """The item as BVH at its own rate (cached in the item) or resampled to ``fps`` (at most
    MAX_EXPORT_FRAMES frames); a key-pose result is warped to meet its keys exactly at that rate."""
    own_fps, frames = (spec.fps, len(item.x)) if item.x is not None else (item.motion.fps, item.motion.num_frames)
    if fps is None or abs(fps - own_fps) < 1e-6 * fps:
        if item.bvh_text is None:
            item.bvh_text = format_bvh(motion_of(spec, item) if item.x is not None else item.motion)
            store.resized(item)
        return item.bvh_text
    check_export_frames(item.label, frames, own_fps, fps)
    if item.x is not None:
        return format_bvh(motion_of(spec, item, fps))
    return format_bvh(resample_motion(item.motion, fps, source=item.label))
