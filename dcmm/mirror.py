"""Left-right mirroring of motion: the same take performed by the mirror-image performer.

A reflection ``M = diag(-1, 1, 1)`` of the world (the plane x = 0; any plane through the Y axis gives the
same motion up to a turn) applied to every joint, with each left joint swapped for its right partner.
In the notation of :mod:`dcmm.kinematics`, joint ``j`` with partner ``m(j)`` and parent ``p`` gets

    grot'_j = (M grot_m(j) M) B_j            (M R M is a rotation again: q -> (x, -y, -z, w))
    lrot'_j = B_p (M lrot_m(j) M) B_j         (B = B^-1: the B below are half turns or the identity)
    lpos'_j = B_p M lpos_m(j)

where ``B_j`` is the fixed turn that maps joint ``j``'s bone frame onto its partner's mirror image:
``B_j o_c = M o_m(c)`` for every child offset ``o_c`` (and End Site). A skeleton whose rest frames are
aligned with the world (CMU, Mixamo) has ``B = I``; one exported with mirrored bone axes (Maya's
"behaviour" mirroring, as in the shared data) has half turns about a bone axis. Where the offsets leave
the choice open (a joint whose only child lies on one axis: I or the half turn about it, the bone's
twist), the motion decides: the choice whose mirrored mean pose is nearer the joint's own mean pose
(a half-turn twist error moves it by ~180 degrees, a real asymmetry of the take by far less).

Exact: world positions of the mirrored motion are ``M`` times the partners' positions (tested for
random poses), and mirroring twice gives the motion back.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from dcmm.errors import InputError
from dcmm.io.bvh import Motion, Skeleton
from dcmm.kinematics import local_to_values, motion_to_local, quat_mul, rotation_angle_deg

# Name patterns of a joint on one side and its other-side name: (pattern, replacement), both directions.
_SIDES = [(r"_L$", "_R"), (r"_R$", "_L"), (r"\.L$", ".R"), (r"\.R$", ".L"), (r"_l$", "_r"), (r"_r$", "_l"),
          (r"^L_", "R_"), (r"^R_", "L_"), (r"^l_", "r_"), (r"^r_", "l_"), (r"Left", "Right"), (r"Right", "Left"),
          (r"left", "right"), (r"right", "left"), (r"LEFT", "RIGHT"), (r"RIGHT", "LEFT"),
          (r"^L(?=[A-Z])", "R"), (r"^R(?=[A-Z])", "L")]
# The proper sign matrices diag(s) (identity, half turns about X, Y, Z) and their quaternions.
_TURNS = {(1, 1, 1): (0.0, 0.0, 0.0, 1.0), (1, -1, -1): (1.0, 0.0, 0.0, 0.0),
          (-1, 1, -1): (0.0, 1.0, 0.0, 0.0), (-1, -1, 1): (0.0, 0.0, 1.0, 0.0)}
_M = np.array([-1.0, 1.0, 1.0])  # the world reflection, as the diagonal it is
MIRRORED = " (mirrored)"  # suffix of a mirrored take's name (its content's left and right swap: parse_name)
_TOLERANCE = 0.02  # offsets must mirror within 2 % of the bone's length (the shared data's: within 0.1 %)


class MirrorError(InputError):
    """A skeleton cannot be mirrored: unpaired sides, or bone offsets that are not left-right symmetric."""


@dataclass(frozen=True)
class Mirror:
    """How to mirror motions of one skeleton (:func:`fit_mirror`)."""

    partner: np.ndarray  # (J,) int: each joint's other-side joint (itself on the midline)
    signs: np.ndarray  # (J, 3) the diagonal of each joint's B_j (a sign matrix of determinant 1)

    @property
    def turns(self) -> np.ndarray:
        """(J, 4) B_j as quaternions."""
        return np.array([_TURNS[tuple(int(v) for v in s)] for s in self.signs])


def partners(skeleton: Skeleton) -> np.ndarray:
    """(J,) the other-side joint of each joint by name (``Hand_L``/``Hand_R``, ``LeftArm``/``RightArm``,
    ``l_hip``/``r_hip``, ...); joints without one are on the midline."""
    names = skeleton.names
    index = {n: i for i, n in enumerate(names)}
    out = np.arange(len(names))
    for i, n in enumerate(names):
        wanted = [other for pattern, replacement in _SIDES if (other := re.sub(pattern, replacement, n, count=1)) != n]
        found = [o for o in wanted if o in index]
        if wanted and not found:
            raise MirrorError(f"joint {n!r} is on one side but no joint is named {wanted[0]!r}: the skeleton's "
                              "sides do not pair up, it cannot be mirrored")
        out[i] = index[found[0]] if found else i
    for i, p in enumerate(skeleton.parents):
        q = skeleton.parents[out[i]]
        if out[out[i]] != i or (p >= 0) != (q >= 0) or (p >= 0 and out[p] != q):
            raise MirrorError(f"joint {names[i]!r} and its other side {names[out[i]]!r} do not hang from "
                              "mirrored parents: the skeleton's left and right sides differ, it cannot be mirrored")
    return out


def _children_offsets(skeleton: Skeleton, j: int, placed: bool) -> list[tuple[int, np.ndarray]]:
    """(child joint or -1 for the End Site, offset) of joint ``j``; ``placed``: leave out the children
    with position channels (their translation is the motion's, mirrored as it is: a root's OFFSET under a
    static joint says nothing of that joint's frame)."""
    out = [(c, skeleton.offsets[c]) for c in np.flatnonzero(skeleton.parents == j)
           if not (placed and any(ch.endswith("position") for ch in skeleton.channels[c]))]
    if skeleton.end_sites[j] is not None:
        out.append((-1, np.asarray(skeleton.end_sites[j], float)))
    return out


def _fitting_signs(skeleton: Skeleton, partner: np.ndarray, j: int, placed: bool) -> list[tuple[int, int, int]]:
    m = partner[j]
    mine, theirs = _children_offsets(skeleton, j, placed), dict(_children_offsets(skeleton, m, placed))
    fits = []
    for signs in _TURNS:
        worst = 0.0
        for c, o in mine:
            target = _M * theirs[partner[c] if c >= 0 else -1]
            worst = max(worst, np.linalg.norm(np.asarray(signs) * o - target) / max(np.linalg.norm(o), 1e-9))
        if worst <= _TOLERANCE:
            fits.append(signs)
    return fits


def _candidate_signs(skeleton: Skeleton, partner: np.ndarray, j: int) -> list[tuple[int, int, int]]:
    """The sign matrices that map joint ``j``'s offsets onto the mirrored offsets of its partner (those of
    children placed by position channels too, unless no sign matrix fits them)."""
    fits = _fitting_signs(skeleton, partner, j, False) or _fitting_signs(skeleton, partner, j, True)
    if not fits:
        raise MirrorError(f"joint {skeleton.names[j]!r}: its bone offsets are not the mirror image of "
                          f"{skeleton.names[partner[j]]!r}'s under any axis flip; the skeleton is not left-right "
                          "symmetric")
    return fits


def _reflect(q: np.ndarray) -> np.ndarray:
    """M R M for rotations R ``[..., 4]``: the reflection of a rotation (axis x kept, y and z negated)."""
    return q * np.array([1.0, -1.0, -1.0, 1.0])


def _mean_rotation(q: np.ndarray) -> np.ndarray:
    """Chordal mean of quaternions ``(N, 4)`` (the principal eigenvector of sum q q^T)."""
    w, v = np.linalg.eigh(q.T @ q)
    return v[:, -1]


def fit_mirror(skeleton: Skeleton, lrot: np.ndarray) -> Mirror:
    """The mirror of ``skeleton``, its bone twists chosen on sample local rotations ``lrot (F, J, 4)``
    (frames of one or many takes; with none, the first fitting turn)."""
    partner = partners(skeleton)
    J = skeleton.num_joints
    signs = np.ones((J, 3), int)
    sample = lrot.reshape(-1, J, 4)
    sample = sample[:: max(1, len(sample) // 2000)]  # (<= ~4000, J, 4): the means need no more
    for j in range(J):  # parents first (file order), so B_p is fixed when joint j's twist is chosen
        fits = _candidate_signs(skeleton, partner, j)
        if len(fits) > 1 and len(sample):
            p = skeleton.parents[j]
            bp = np.array(_TURNS[tuple(signs[p])] if p >= 0 else _TURNS[(1, 1, 1)])
            mirrored = quat_mul(bp, _reflect(sample[:, partner[j]]))  # (N, 4) before B_j
            own = _mean_rotation(sample[:, j])
            gaps = [float(rotation_angle_deg(_mean_rotation(quat_mul(mirrored, np.array(_TURNS[f]))), own))
                    for f in fits]
            fits = [fits[int(np.argmin(gaps))]]
        signs[j] = fits[0]
    return Mirror(partner, signs)


def mirror_local(mirror: Mirror, parents: np.ndarray, lrot: np.ndarray, lpos: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Mirrored local rotations and translations ``[..., J, 4]``, ``[..., J, 3]`` (module docstring)."""
    root, turns = parents < 0, mirror.turns
    bp_signs = np.where(root[:, None], 1, mirror.signs[np.maximum(parents, 0)])  # (J, 3) diag(B_p)
    bp = np.where(root[:, None], [0.0, 0.0, 0.0, 1.0], turns[np.maximum(parents, 0)])  # (J, 4)
    rot = quat_mul(quat_mul(bp, _reflect(lrot[..., mirror.partner, :])), turns)
    rot = rot * np.where(rot[..., 3:] < 0, -1.0, 1.0)  # the w >= 0 hemisphere
    pos = bp_signs * (_M * lpos[..., mirror.partner, :])
    return rot, pos


def mirror_motion(motion: Motion, mirror: Mirror | None = None) -> Motion:
    """``motion`` performed by its mirror image (same skeleton, same channels, same frame rate)."""
    lrot, lpos = motion_to_local(motion)
    mirror = mirror or fit_mirror(motion.skeleton, lrot)
    rot, pos = mirror_local(mirror, motion.skeleton.parents, lrot, lpos)
    values = local_to_values(motion.skeleton, rot, pos)
    return Motion(motion.skeleton, motion.frame_time, values, source=motion.source + MIRRORED)


def add_mirrored_takes(names: list[str], test_file: np.ndarray, cuts: list, motions: list, seqs: list):
    """Data preparation (``dcmm prepare --mirror``): each training take's mirror image as one more
    training file after the real ones, from the resampled sequences ``seqs`` of (file, phase, lrot, lpos).
    Test files are not mirrored (the evaluation stays on real held-out motion), nor a time split's
    held-out ends (the window loop drops them). Returns the grown lists and the mirrored files' indices."""
    train = [s for s in seqs if not test_file[s[0]]]
    if not train:
        return names, test_file, cuts, motions, seqs, set()
    skeleton = motions[train[0][0]][1].skeleton
    sample = train[:: max(1, len(train) // 100)]  # ~100 sequences choose the bone twists (dcmm.mirror)
    mirror = fit_mirror(skeleton, np.concatenate([s[2] for s in sample]))
    index: dict[int, int] = {}  # real file -> its mirror image
    names, cuts, motions, seqs = list(names), list(cuts), list(motions), list(seqs)
    for i, p, lr, lp in train:
        if i not in index:
            index[i] = len(names)
            names.append(names[i] + MIRRORED)
            cuts.append(cuts[i])
            motions.append((names[-1], motions[i][1]))
        seqs.append((index[i], p, *mirror_local(mirror, skeleton.parents, lr, lp)))
    return names, np.concatenate([test_file, np.zeros(len(index), bool)]), cuts, motions, seqs, set(index.values())
