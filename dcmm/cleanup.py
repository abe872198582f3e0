"""Foot-contact clean-up: pin planted feet with analytic two-bone IK (the paper's main weakness).

The generator estimates the root (velocity, yaw rate) per frame, so feet that should stay planted
slide. For every detected contact interval this module pins the foot's planted point (the ankle;
the toe while the heel is lifted) to where it was planted, bends the leg to reach it (hip -> knee
-> ankle, law of cosines, knee kept in its current bending plane), keeps the foot's world rotation,
and blends the correction in and out over a few frames. Contacts that barely slide (clean data)
are left alone. :func:`clean_foot_contacts_within` cleans only some frames between fixed ones (a
transition between two clips): a contact that reaches a fixed frame keeps the foot where it is there.

Shapes follow :mod:`dcmm.kinematics`: ``lrot`` / ``lpos`` are ``(T, J, 4)`` / ``(T, J, 3)`` local
poses, quaternions scalar-last ``(x, y, z, w)``, world Y up, file units (centimetres in the data).
Only the local rotations of the upper leg, lower leg and foot joints change; the root does not move.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dcmm.io.bvh import Motion, Skeleton
from dcmm.kinematics import forward_kinematics, motion_from_local, motion_to_local, quat_apply, quat_inv, quat_mul
from dcmm.legik import EPS, LegChain, children, solve_leg_ik


class NoLegChainWarning(UserWarning):
    """The skeleton has no hip > knee > ankle chain ending in a joint named "foot"."""


@dataclass
class CleanupConfig:
    contact_height: float = 5.0  # cm: a planted point (ankle, or toe when the heel is lifted) at most
    #                              this far above its floor (its lowest height over the clip, both
    #                              feet) is low
    contact_speed: float = 60.0  # cm/s: a low point moving horizontally slower than this is planted
    #                              (generous: feet that slide are what we want to catch)
    min_contact: int = 2  # frames: shorter contact runs (flickers) are dropped
    max_gap: int = 1  # frames: gaps this short between two contact runs are filled
    min_slide: float = 2.0  # cm: contacts whose planted point strays less than this from its pin are
    #                         left alone (clean data stays untouched)
    max_shift: float = float("inf")  # cm: the pin moves a foot at most this far from where it was
    #                                  (beyond it, a gliding foot is dragged along: no over-stretched leg)
    blend: int = 3  # frames on each side of a contact interval over which the correction fades out
    toe_pivot_margin: float = 1.0  # cm: where the ankle is this much higher above its floor than the toe
    #                              above its own (heel lifted), the toe is the planted point; inf: never
    pin_height: str = "mean"  # planted point's height in a contact: "mean" (over the interval's
    #                           frames with that pivot, never below its floor) or "floor" (the
    #                           lowest height of that point of this foot over the clip)


def _scale_rotation(q: np.ndarray, w: float) -> np.ndarray:
    """slerp(identity, q, w) for quaternions ``[..., 4]`` (shortest path)."""
    rv = Rotation.from_quat(q.reshape(-1, 4)).as_rotvec() * w
    return Rotation.from_rotvec(rv).as_quat().reshape(q.shape)


# --------------------------------------------------------------------------------------------
# Skeleton: which joints are legs


def find_leg_chains(skeleton: Skeleton) -> list[LegChain]:
    """Legs of a skeleton: a joint named "*foot*" (not "*toe*") with a parent and a grandparent
    (neither named "*foot*", so that legs share no joints).

    Feet that have a child named "*toe*" are preferred; if no foot has one, every "*foot*" joint
    is taken (its End Site or first child, if any, then plays the toe for contact heights).
    """
    names = [n.lower() for n in skeleton.names]
    par = skeleton.parents
    feet = [j for j, n in enumerate(names) if "foot" in n and "toe" not in n and par[j] >= 0 and par[par[j]] >= 0
            and "foot" not in names[par[j]] and "foot" not in names[par[par[j]]]]  # legs must not overlap
    toe_of = {j: next((c for c in children(par, j) if "toe" in names[c]), -1) for j in feet}
    if any(t >= 0 for t in toe_of.values()):
        feet = [j for j in feet if toe_of[j] >= 0]
    return [LegChain(hip=int(par[par[j]]), knee=int(par[j]), ankle=j, toe=toe_of[j]) for j in feet]


def foot_points(skeleton: Skeleton, chains: list[LegChain], grot: np.ndarray, gpos: np.ndarray):
    """World ankle and toe positions ``(T, n_feet, 3)`` each.

    The toe is the toe joint, else the ankle's End Site, else its first child, else the ankle itself.
    """
    ankle = gpos[:, [c.ankle for c in chains]]
    toes = []
    for c in chains:
        kids = children(skeleton.parents, c.ankle)
        if c.toe >= 0:
            toes.append(gpos[:, c.toe])
        elif skeleton.end_sites[c.ankle] is not None:
            toes.append(gpos[:, c.ankle] + quat_apply(grot[:, c.ankle], skeleton.end_sites[c.ankle]))
        else:
            toes.append(gpos[:, kids[0] if kids else c.ankle])
    return ankle, np.stack(toes, axis=1)


# --------------------------------------------------------------------------------------------
# Contact detection


def horizontal_speed(p: np.ndarray, fps: float) -> np.ndarray:
    """(T, ...) horizontal (x, z) speed in units/s of positions ``p (T, ..., 3)``, central differences."""
    if len(p) < 2:
        return np.zeros(p.shape[:-1])
    return np.linalg.norm(np.gradient(p[..., [0, 2]], axis=0), axis=-1) * fps


def clean_runs(mask: np.ndarray, min_len: int, max_gap: int) -> np.ndarray:
    """A 1-D bool mask with gaps of at most ``max_gap`` filled, then runs shorter than ``min_len`` removed."""
    out = mask.astype(bool).copy()
    for s, e in intervals(~out):  # gaps, filled only between two runs
        if s > 0 and e < len(out) - 1 and e - s + 1 <= max_gap:
            out[s:e + 1] = True
    for s, e in intervals(out):
        if e - s + 1 < min_len:
            out[s:e + 1] = False
    return out


def intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive ``(start, end)`` frame pairs of the True runs of a 1-D mask."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(int))
    return list(zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist()))


def toe_pivots(ankle: np.ndarray, toe: np.ndarray, cfg: CleanupConfig) -> np.ndarray:
    """(T, n_feet) bool: the toe, not the ankle, is the foot's planted point (heel lifted).

    Heights are taken above each point's floor (its lowest height over the clip, both feet).
    """
    rise = (ankle[..., 1] - ankle[..., 1].min()) - (toe[..., 1] - toe[..., 1].min())
    return rise > cfg.toe_pivot_margin


def _contacts_from_points(ankle: np.ndarray, toe: np.ndarray, fps: float, cfg: CleanupConfig) -> np.ndarray:
    """(T, n_feet) contact mask from world ankle / toe positions ``(T, n_feet, 3)``.

    The foot's planted point (ankle, or toe where :func:`toe_pivots`) must be low and slow.
    """
    on_toe = toe_pivots(ankle, toe, cfg)  # (T, n)
    height = np.where(on_toe, toe[..., 1] - toe[..., 1].min(), ankle[..., 1] - ankle[..., 1].min())
    speed = np.where(on_toe, horizontal_speed(toe, fps), horizontal_speed(ankle, fps))  # same point both sides
    raw = (height < cfg.contact_height) & (speed < cfg.contact_speed)
    return np.stack([clean_runs(raw[:, f], cfg.min_contact, cfg.max_gap) for f in range(raw.shape[1])], axis=1)


def detect_contacts(skeleton: Skeleton, lrot: np.ndarray, lpos: np.ndarray, fps: float,
                    cfg: CleanupConfig | None = None) -> np.ndarray:
    """(T, n_feet) bool: foot f (``find_leg_chains(skeleton)[f]``) is planted at frame t.

    The foot's planted point (its ankle, or its toe where the heel is lifted: :func:`toe_pivots`)
    is low (within ``contact_height`` of its floor) and slow (horizontal speed below
    ``contact_speed``); flickers are then removed (:func:`clean_runs`). No legs: a ``(T, 0)`` mask.
    """
    cfg = CleanupConfig() if cfg is None else cfg
    chains = find_leg_chains(skeleton)
    if not chains or not len(lrot):
        return np.zeros((lrot.shape[0], len(chains)), dtype=bool)
    grot, gpos = forward_kinematics(skeleton.parents, lrot, lpos)
    return _contacts_from_points(*foot_points(skeleton, chains, grot, gpos), fps, cfg)


def sliding_frames(skeleton: Skeleton, lrot: np.ndarray, lpos: np.ndarray, fps: float, slide_speed: float,
                   cfg: CleanupConfig | None = None) -> np.ndarray:
    """(T, n_feet) bool: foot f is planted (:func:`detect_contacts`) yet its planted point moves
    horizontally faster than ``slide_speed`` (units/s): foot skating."""
    cfg = CleanupConfig() if cfg is None else cfg
    chains = find_leg_chains(skeleton)
    if not chains or not len(lrot):
        return np.zeros((lrot.shape[0], len(chains)), dtype=bool)
    grot, gpos = forward_kinematics(skeleton.parents, lrot, lpos)
    ankle, toe = foot_points(skeleton, chains, grot, gpos)
    contact = _contacts_from_points(ankle, toe, fps, cfg)
    speed = np.where(toe_pivots(ankle, toe, cfg), horizontal_speed(toe, fps), horizontal_speed(ankle, fps))
    return contact & (speed > slide_speed)



# --------------------------------------------------------------------------------------------
# Clean-up


def _first_pin(ankle: np.ndarray, toe: np.ndarray, pivot: np.ndarray, s: int, e: int, cfg: CleanupConfig) -> np.ndarray:
    """(3,) ground position of contact ``[s, e]``'s first planted point (toe if ``pivot[s]``, else ankle).

    Horizontal: where it is at ``s``; height: its mean over the contact's frames with the same pivot
    (``pin_height="mean"``) or its floor, and never below its floor.
    """
    point = toe if pivot[s] else ankle  # (T, 3)
    floor = point[:, 1].min()
    same = pivot[s:e + 1] == pivot[s]
    height = point[s:e + 1, 1][same].mean() if cfg.pin_height == "mean" else floor
    return np.array([point[s, 0], max(height, floor), point[s, 2]])


def pinned_targets(ankle: np.ndarray, toe: np.ndarray, pivot: np.ndarray, spans: list[tuple[int, int]],
                   cfg: CleanupConfig) -> np.ndarray:
    """(T, 3) ankle target per frame, NaN outside contacts, for one foot (paths ``(T, 3)``).

    The planted point (the ankle, or the toe where ``pivot (T,)`` says the heel is lifted) stays
    where it was planted: at the contact's start (:func:`_first_pin`), or, when the pivot changes,
    where the new pivot is at that moment (no jump). The foot keeps its world rotation, so the ankle
    target is the planted point minus the pivot's offset from the ankle.
    """
    target = np.full_like(ankle, np.nan)
    for s, e in spans:
        frames = np.arange(s, e + 1)
        target[frames] = walk_targets(ankle, toe, pivot, frames, _first_pin(ankle, toe, pivot, s, e, cfg))
    return target


def walk_targets(ankle: np.ndarray, toe: np.ndarray, pivot: np.ndarray, frames: np.ndarray,
                 ground: np.ndarray) -> np.ndarray:
    """(len(frames), 3) ankle targets along consecutive ``frames`` (forwards or backwards in time)
    that keep the planted point on ``ground (3,)``, the point planted at ``frames[0]``; where the
    pivot changes, the new planted point stays where it is at that moment (no jump)."""
    out = np.empty((len(frames), 3))
    for i, t in enumerate(frames):
        if i > 0 and pivot[t] != pivot[frames[i - 1]]:  # new pivot: plant it where it is now
            prev = frames[i - 1]
            ground = out[i - 1] + (toe[prev] - ankle[prev] if pivot[t] else 0.0)
        out[i] = ground - (toe[t] - ankle[t] if pivot[t] else 0.0)
    return out


def _blend_weight(k: int, blend: int) -> float:
    """Weight of the correction ``k`` frames outside a contact (1 inside), smoothstep to 0."""
    x = 1.0 - k / (blend + 1)
    return x * x * (3 - 2 * x)


def _blend_zones(spans: list[tuple[int, int]], T: int, blend: int) -> list[tuple[int, int, float]]:
    """``(frame, boundary frame, weight)`` for frames just outside each contact (not in another)."""
    inside = np.zeros(T, bool)
    for s, e in spans:
        inside[s:e + 1] = True
    nearest: dict[int, tuple[int, float]] = {}  # frame -> (edge, weight) of its nearest contact edge
    for s, e in spans:
        for k in range(1, blend + 1):
            for t, edge in ((s - k, s), (e + k, e)):
                w = _blend_weight(k, blend)
                if 0 <= t < T and not inside[t] and w > nearest.get(t, (0, 0.0))[1]:
                    nearest[t] = (edge, w)  # between two close contacts only the nearer one applies
    return [(t, edge, w) for t, (edge, w) in sorted(nearest.items())]


def _apply_blends(out: np.ndarray, src: np.ndarray, zones, joints: list[int]) -> None:
    """Carry each boundary frame's local correction (``out`` vs ``src``) to nearby frames, scaled."""
    delta = {j: quat_mul(out[:, j], quat_inv(src[:, j])) for j in joints}  # (T, 4) per joint
    for t, edge, w in zones:
        for j in joints:
            out[t, j] = quat_mul(_scale_rotation(delta[j][edge], w), out[t, j])


def _keep_foot_world(parents, out, lpos, frames: np.ndarray, chain: LegChain, g_foot: np.ndarray) -> None:
    """Re-orient the foot at ``frames`` so that its world rotation is ``g_foot (T, 4)`` again."""
    g_new = forward_kinematics(parents, out[frames], lpos[frames])[0]
    out[frames, chain.ankle] = quat_mul(quat_inv(g_new[:, chain.knee]), g_foot[frames])


def _slide(target: np.ndarray, ankle: np.ndarray, s: int, e: int) -> float:
    """Largest horizontal distance (cm) between the ankle and its pinned target in contact ``[s, e]``."""
    return float(np.linalg.norm((target[s:e + 1] - ankle[s:e + 1])[:, [0, 2]], axis=-1).max())


def leash(target: np.ndarray, ankle: np.ndarray, max_shift: float) -> np.ndarray:
    """``target (T, 3)`` moved horizontally towards ``ankle`` so that it is at most ``max_shift`` away.

    A foot that glides further than the leash is dragged along instead of stretching the leg.
    """
    d = (target - ankle)[:, [0, 2]]  # (T, 2), NaN outside contacts
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    scale = np.where(n > max_shift, max_shift / np.maximum(n, EPS), 1.0)
    out = target.copy()
    out[:, [0, 2]] = ankle[:, [0, 2]] + d * scale
    return out


def clean_leg(parents, lrot, lpos, chain: LegChain, contact: np.ndarray, ankle: np.ndarray, toe: np.ndarray,
              pivot: np.ndarray, cfg: CleanupConfig) -> np.ndarray:
    """Local rotations ``(T, J, 4)`` with one leg pinned during its contact mask ``(T,)``.

    ``ankle``, ``toe``: the foot's world paths ``(T, 3)``; ``pivot (T,)``: the toe is the planted point.
    """
    spans = intervals(contact)
    return pin_leg(parents, lrot, lpos, chain, spans, pinned_targets(ankle, toe, pivot, spans, cfg), ankle, toe, cfg)


def pin_leg(parents, lrot, lpos, chain: LegChain, spans: list[tuple[int, int]], target: np.ndarray, ankle: np.ndarray,
            toe: np.ndarray, cfg: CleanupConfig, editable: np.ndarray | None = None) -> np.ndarray:
    """Local rotations ``(T, J, 4)`` with the leg's ankle on ``target (T, 3)`` in each contact span
    that strays at least ``cfg.min_slide`` from it, blended out over ``cfg.blend`` frames; only
    frames where ``editable (T,)`` (default: all) change."""
    spans = [(s, e) for s, e in spans if _slide(target, ankle, s, e) >= cfg.min_slide]
    target = leash(target, ankle, cfg.max_shift)
    if not spans:
        return lrot.copy()
    on = np.zeros(len(lrot), bool)
    for s, e in spans:
        on[s:e + 1] = True
    if editable is not None:
        on &= editable
    out = lrot.copy()
    out[on] = solve_leg_ik(parents, lrot[on], lpos[on], chain, target[on], bend=(toe - ankle)[on])
    zones = _blend_zones(spans, len(lrot), cfg.blend)
    if editable is not None:
        zones = [z for z in zones if editable[z[0]]]
    _apply_blends(out, lrot, zones, [chain.hip, chain.knee])
    g_foot = forward_kinematics(parents, lrot, lpos)[0][:, chain.ankle]
    if zones:
        _keep_foot_world(parents, out, lpos, np.array(sorted({t for t, _, _ in zones})), chain, g_foot)
    return out


def clean_foot_contacts(skeleton: Skeleton, lrot: np.ndarray, lpos: np.ndarray, fps: float,
                        cfg: CleanupConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pin every planted foot (:func:`detect_contacts`) with two-bone IK; new ``(lrot, lpos)`` arrays.

    Within a contact the planted point stays where it was planted (:func:`pinned_targets`); the
    correction fades out over ``cfg.blend`` frames on both sides. Without legs the input comes
    back unchanged (copied) and a :class:`NoLegChainWarning` says so.
    """
    cfg = CleanupConfig() if cfg is None else cfg
    lrot, lpos = np.asarray(lrot, dtype=np.float64), np.asarray(lpos, dtype=np.float64)
    chains = find_leg_chains(skeleton)
    if not len(lrot):
        return lrot.copy(), lpos.copy()
    if not chains:
        warnings.warn("no hip > knee > foot chain found; foot contacts left as they are", NoLegChainWarning,
                      stacklevel=2)
        return lrot.copy(), lpos.copy()
    grot, gpos = forward_kinematics(skeleton.parents, lrot, lpos)
    ankle, toe = foot_points(skeleton, chains, grot, gpos)
    contact = _contacts_from_points(ankle, toe, fps, cfg)  # (T, n_feet)
    pivot = toe_pivots(ankle, toe, cfg)  # (T, n_feet)
    out = lrot.copy()
    for f, chain in enumerate(chains):  # legs share no joints: each one edits only its own
        leg = clean_leg(skeleton.parents, lrot, lpos, chain, contact[:, f], ankle[:, f], toe[:, f], pivot[:, f], cfg)
        for j in (chain.hip, chain.knee, chain.ankle):
            out[:, j] = leg[:, j]
    return out, lpos.copy()


def clean_motion(motion: Motion, cfg: CleanupConfig | None = None, source: str | None = None) -> Motion:
    """:func:`clean_foot_contacts` of a BVH motion at its own frame rate, as a new motion."""
    cfg = CleanupConfig() if cfg is None else cfg
    lrot, lpos = clean_foot_contacts(motion.skeleton, *motion_to_local(motion), motion.fps, cfg)
    return motion_from_local(motion.skeleton, lrot, lpos, motion.fps, motion.source if source is None else source)


# --------------------------------------------------------------------------------------------
# Clean-up of some frames between fixed ones (a transition between two clips)


def anchored_targets(ankle: np.ndarray, toe: np.ndarray, pivot: np.ndarray, s: int, e: int, lo: int, hi: int,
                     cfg: CleanupConfig) -> np.ndarray:
    """(T, 3) ankle targets of contact ``[s, e]`` on frames ``lo..hi-1`` (NaN elsewhere) when the
    frames outside them are fixed: a contact that began on a fixed frame before ``lo`` keeps its
    foot where frame ``lo - 1`` holds it; one that goes on into a fixed frame at ``hi`` is planted
    where frame ``hi`` holds it (walking backwards in time); one that does both goes from the first
    pin to the second linearly (the least sliding that meets both); one within ``lo..hi-1`` is
    pinned as :func:`pinned_targets` pins it."""
    a, b = max(s, lo), min(e, hi - 1)
    target = np.full_like(ankle, np.nan)
    if a > b:
        return target
    before, after = s < lo, e >= hi
    if not (before or after):
        return pinned_targets(ankle, toe, pivot, [(a, b)], cfg)
    plant = lambda t: toe[t] if pivot[t] else ankle[t]  # noqa: E731  the planted point at frame t
    if before:
        fwd = walk_targets(ankle, toe, pivot, np.arange(lo - 1, b + 1), plant(lo - 1))[1:]  # (b - a + 1, 3)
    if after:
        bwd = walk_targets(ankle, toe, pivot, np.arange(hi, a - 1, -1), plant(hi))[1:][::-1]
    if before and after:
        w = (np.arange(a, b + 1) - (lo - 1)) / (hi - (lo - 1))  # 0 at the fixed frame before, 1 at the one after
        target[a:b + 1] = (1 - w[:, None]) * fwd + w[:, None] * bwd
    else:
        target[a:b + 1] = fwd if before else bwd
    return target


def clean_foot_contacts_within(skeleton: Skeleton, lrot: np.ndarray, lpos: np.ndarray, fps: float, lo: int, hi: int,
                               cfg: CleanupConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`clean_foot_contacts` that changes only frames ``lo..hi-1``; the frames before and after
    are fixed, and a contact that reaches them is pinned where they hold the foot
    (:func:`anchored_targets`), so the cleaned frames join the fixed ones with no jump of the foot.
    Contacts are detected over all frames (those that cross into the fixed frames included)."""
    cfg = CleanupConfig() if cfg is None else cfg
    lrot, lpos = np.asarray(lrot, dtype=np.float64), np.asarray(lpos, dtype=np.float64)
    T = len(lrot)
    if not 0 <= lo <= hi <= T:
        raise ValueError(f"frames {lo}..{hi - 1} to clean are not within the motion's {T} frames")
    chains = find_leg_chains(skeleton)
    if lo == hi or not chains:
        return lrot.copy(), lpos.copy()
    grot, gpos = forward_kinematics(skeleton.parents, lrot, lpos)
    ankle, toe = foot_points(skeleton, chains, grot, gpos)
    contact = _contacts_from_points(ankle, toe, fps, cfg)  # (T, n_feet)
    pivot = toe_pivots(ankle, toe, cfg)
    editable = np.zeros(T, bool)
    editable[lo:hi] = True
    out = lrot.copy()
    for f, chain in enumerate(chains):
        spans, target = [], np.full((T, 3), np.nan)
        for s, e in intervals(contact[:, f]):
            t = anchored_targets(ankle[:, f], toe[:, f], pivot[:, f], s, e, lo, hi, cfg)
            if np.isfinite(t[:, 0]).any():
                spans.append((max(s, lo), min(e, hi - 1)))
                target[spans[-1][0]:spans[-1][1] + 1] = t[spans[-1][0]:spans[-1][1] + 1]
        leg = pin_leg(skeleton.parents, lrot, lpos, chain, spans, target, ankle[:, f], toe[:, f], cfg, editable)
        for j in (chain.hip, chain.knee, chain.ankle):
            out[:, j] = leg[:, j]
    return out, lpos.copy()
