"""Transitions from one clip to another, and long motions joined by them (paper 4.3 and beyond).

Notation. ``A`` and ``B`` are normalised clips (T, D). A transition ``X`` (L, D) *leaves* A at frame
``leave`` (X[0] stands where A[leave] stood) and *enters* B at frame ``enter`` (X[L-1] stands where
B[enter] stands); the motion it makes is

    A[:leave] ++ X ++ B[enter + 1:]                                                        (1)

Ways to make X (``via``; benchmarks/transitions.py measures each, the README has the table):
- ``"paper"``: frame t of G(z(s_t)) with s_t = t / (T - 1) along the slerp from z_A to z_B (paper
  4.3). Every frame comes from a different latent's clip, so the motion shakes; it always leaves A at
  frame 0 and enters B at frame T - 1, over T frames.
- ``"eased"``: the same with smoothstep s_t = 3u^2 - 2u^3, u = t / (T - 1).
- ``"path"``: the latent path z_1..z_{T-2} (ends fixed) optimised with Adam for low acceleration
  and jerk of the diagonal clip, starting from the slerp.
- ``"search"`` (the default): one clip of one latent, found by the key-pose search, whose first
  ``match`` frames are A[leave:leave + match] and whose last ``match`` frames are
  B[enter - match + 1:enter + 1] (timed keys), so the transition is a generated clip like any other;
  z is then refined (Adam) with a foot-skating penalty added to the keys (:func:`foot_skate`). Then,
  in this order (benchmarks/transitions.py measured each step on real pairs):
  1. *edges*: the generator's first and last ``edge`` frames accelerate 2-3 times as hard as its
     others (its convolutions' borders), so the transition plays the clip's middle where it can and
     replaces the edge frames it must play by constant-velocity extrapolation (:func:`repair_edges`);
  2. *low-pass*: a Gaussian of ``smooth`` frames (generated clips have sharper accelerations than
     real motion; :func:`low_pass`);
  3. *inertialization* (Bollo 2016): the keys are met only approximately, so the offset of X from A
     at frame 0 (value and velocity) decays to zero over ``blend`` frames along a quintic, and so does
     the offset from B at frame L - 1, backwards in time. The motion (1) then equals A up to
     ``leave`` and B from ``enter`` with continuous velocity at both seams;
  4. *planted feet*: the generated clip slides its feet in about half of its frames, and the
     inertialization blend adds more (root and legs offset differently); every contact within
     X[1..L-2] is pinned with leg IK, a contact that reaches A's end or B's start staying where A or
     B holds the foot (:func:`pin_feet`, :func:`dcmm.cleanup.clean_foot_contacts_within`). X[0] and
     X[L-1] stay A[leave] and B[enter].
  It needs no latents: any two clips (real motion too) can be joined.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from dcmm.errors import InputError
from dcmm.features import FeatureSpec

VIAS = ("search", "paper", "eased", "path")
DEFAULT_VIA = "search"


@dataclass
class TransitionConfig:
    """How a transition is made (defaults: the best measured in benchmarks/transitions.py)."""

    via: str = DEFAULT_VIA  # one of VIAS
    frames: int | None = None  # L: transition length in frames (search); None = the model's clip (3 s at 10 fps)
    leave: int | None = None  # frame of A where it begins; None: paper 0, search T - match - edge (A plays but
    #                           its last frames)
    enter: int | None = None  # frame of B where it ends; None: paper T - 1, search match - 1 + edge (B plays but
    #                           its first frames)
    match: int = 2  # search: frames pinned to A and to B at each end (2 carry pose and velocity)
    blend: float = 8.0  # search: frames over which a seam's offset decays (0.8 s at 10 fps); 0 = no inertialization
    edge: int = 3  # search: frames at each end of a generated clip not played as they are (2-3x as jerky as
    #               the rest): the transition takes the clip's middle where it can and extrapolates over the
    #               edge frames it must use; by default it also leaves A and enters B this far from their ends
    smooth: float = 0.7  # search: std (frames) of the Gaussian low-pass on the searched clip (0 = none; on real
    #                     pairs 0.5 brings peak acceleration just under the real clips', 0.7 with a margin)
    pin_feet: bool = True  # search: pin planted feet through the transition (leg IK), contacts reaching A or B
    #                        staying where A or B holds the foot; off: the feet slide as the generator's do
    method: str = "fast"  # search: key-pose search method (dcmm.search.METHODS); fast measured smoother than precise
    feet: float = 3.0  # search: weight of the foot-skating penalty in the refinement of z (0 = none; with feet
    #                    pinned, 3 slides 0.073 / 0.106 on latent / real pairs, 0 slides 0.115 / 0.100)
    feet_steps: int = 60  # search: Adam steps of that refinement
    feet_lr: float = 0.05  # search: its learning rate
    path_steps: int = 50  # path: Adam steps on the latent path
    path_lr: float = 0.01  # path: Adam learning rate
    seed: int = 0  # search: seed of the key-pose search


@dataclass
class Transition:
    """A transition X and where it joins its two clips (eq. (1))."""

    clip: np.ndarray  # (L, D) normalised
    leave: int  # X[0] stands at A[leave]
    enter: int  # X[L-1] stands at B[enter]
    z: np.ndarray | None = None  # search: the latent whose clip is the transition (before inertialization)
    key_error_deg: float = 0.0  # search: mean joint-angle error at the pinned frames before inertialization
    raw: np.ndarray | None = None  # search: (L, D) the searched clip's frames X plays, as generated (before
    #                                edge repair, low-pass, inertialization and pinned feet)
    first: int = 0  # search: the generated frame raw[0] is

    def motion(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The whole motion A[:leave] ++ X ++ B[enter + 1:] (eq. (1))."""
        return np.concatenate([a[:self.leave], self.clip, b[self.enter + 1:]])


def resolve(cfg: TransitionConfig, T: int) -> tuple[int, int, int]:
    """(L, leave, enter) of a config for clips of T frames; ValueError naming the bad option."""
    if cfg.via not in VIAS:
        raise InputError(f"unknown transition --via {cfg.via!r}; choose from {list(VIAS)}")
    if cfg.via != "search":
        if cfg.frames not in (None, T) or cfg.leave not in (None, 0) or cfg.enter not in (None, T - 1):
            raise InputError(f"--via {cfg.via} plays frame t of G(z(s_t)) for t = 0..{T - 1}: it leaves A at frame 0 "
                             f"and enters B at frame {T - 1} over {T} frames; use --via search for other "
                             "lengths or frames")
        return T, 0, T - 1
    k = cfg.match
    L = T if cfg.frames is None else cfg.frames
    if not 1 <= k <= T // 2:
        raise InputError(f"match must be between 1 and {T // 2} frames, not {k}")
    if not 2 * k <= L <= T:
        raise InputError(f"transition length must be between {2 * k} (2 x match) and {T} frames (one clip), not {L}")
    if cfg.edge < 0 or cfg.smooth < 0:
        raise InputError(f"edge and smooth must be >= 0 frames, not {cfg.edge} and {cfg.smooth}")
    if (cfg.leave is None or cfg.enter is None) and k + cfg.edge > T:
        raise InputError(f"match + edge must be at most the clip's {T} frames, not {k} + {cfg.edge}")
    leave = T - k - cfg.edge if cfg.leave is None else cfg.leave
    enter = k - 1 + cfg.edge if cfg.enter is None else cfg.enter
    if not 0 <= leave <= T - k:
        raise InputError(f"leave must be a frame of A in 0..{T - k} (the {k} matched frames must fit), not {leave}")
    if not k - 1 <= enter <= T - 1:
        raise InputError(f"enter must be a frame of B in {k - 1}..{T - 1} (the {k} matched frames must fit), "
                         f"not {enter}")
    if cfg.blend < 0:
        raise InputError(f"blend must be >= 0 frames, not {cfg.blend}")
    return L, leave, enter


# ---- latent paths (paper 4.3 and variants) ------------------------------------------------------


def _diagonal(clips: np.ndarray) -> np.ndarray:
    """Frame t of clip t: (T, T, D) -> (T, D)."""
    T = len(clips)
    return clips[np.arange(T), np.arange(T)]


def eased_transition(G: torch.nn.Module, z0, z1, d0=None, d1=None) -> np.ndarray:
    """Frame t of G(z(s_t)) with smoothstep s_t (slow near both ends)."""
    from dcmm.paths import decode_latents, lerp_details, slerp

    u = np.linspace(0.0, 1.0, G.cfg.frames)
    s = u * u * (3.0 - 2.0 * u)
    return _diagonal(decode_latents(G, slerp(z0, z1, s), lerp_details(G, d0, d1, s)))


def path_transition(G: torch.nn.Module, z0, z1, d0=None, d1=None, steps: int = 50, lr: float = 0.01) -> np.ndarray:
    """Frame t of G(z_t), the inner latents z_1..z_{T-2} optimised (Adam, from the slerp) for low
    mean squared acceleration plus 0.1 x jerk of that diagonal clip; z_0 = z_A, z_{T-1} = z_B."""
    from dcmm.paths import lerp_details, slerp
    from dcmm.models import project_latent

    T = G.cfg.frames
    s = np.linspace(0.0, 1.0, T)
    base = torch.tensor(slerp(z0, z1, s), dtype=torch.float32)  # (T, N)
    dd = lerp_details(G, d0, d1, s)
    detail = None if dd is None else torch.tensor(dd, dtype=torch.float32)
    delta = torch.zeros(T - 2, base.shape[1], requires_grad=True)
    idx = torch.arange(T)

    def diagonal() -> torch.Tensor:
        z = project_latent(torch.cat([base[:1], base[1:-1] + delta, base[-1:]]))
        return (G(z) if detail is None else G(z, detail=detail))[idx, idx]  # (T, D)

    opt = torch.optim.Adam([delta], lr=lr)
    for _ in range(steps):
        x = diagonal()
        loss = torch.diff(x, n=2, dim=0).pow(2).sum(-1).mean() + 0.1 * torch.diff(x, n=3, dim=0).pow(2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return diagonal().numpy()


# ---- search and inertialization -----------------------------------------------------------------


def quintic_offset(x0: np.ndarray, v0: np.ndarray, t1: float, t: np.ndarray) -> np.ndarray:
    """Inertialization offset (Bollo 2016), per channel: the quintic x(t) with x(0) = x0, x'(0) = v0,
    x(t1) = x'(t1) = x''(t1) = 0 (and zero after t1), for x0, v0 (D,) and times t (F,) -> (F, D).
    As in the talk, a velocity heading away from zero is dropped and t1 is shortened to -5 x0 / v0
    where the offset would overshoot zero."""
    x0, v0 = np.asarray(x0, float), np.asarray(v0, float)
    v0 = np.where(v0 * x0 > 0, 0.0, v0)
    with np.errstate(divide="ignore", invalid="ignore"):
        limit = np.where(v0 != 0, -5.0 * x0 / v0, t1)
    t1 = np.clip(np.minimum(t1, limit), 1e-6, None)  # (D,)
    a0 = (-8.0 * v0 * t1 - 20.0 * x0) / t1 ** 2
    c5 = -(a0 * t1 ** 2 + 6.0 * v0 * t1 + 12.0 * x0) / (2.0 * t1 ** 5)
    c4 = (3.0 * a0 * t1 ** 2 + 16.0 * v0 * t1 + 30.0 * x0) / (2.0 * t1 ** 4)
    c3 = -(3.0 * a0 * t1 ** 2 + 12.0 * v0 * t1 + 20.0 * x0) / (2.0 * t1 ** 3)
    t = np.asarray(t, float)[:, None]  # (F, 1)
    x = c5 * t ** 5 + c4 * t ** 4 + c3 * t ** 3 + 0.5 * a0 * t ** 2 + v0 * t + x0
    return np.where(t < t1, x, 0.0)


def _velocity(c: np.ndarray, f: int) -> np.ndarray:
    """Velocity of clip ``c`` at frame ``f`` (backward difference; forward at frame 0)."""
    return c[f] - c[f - 1] if f > 0 else c[1] - c[0]


def inertialize(x: np.ndarray, a: np.ndarray, leave: int, b: np.ndarray, enter: int, blend: float) -> np.ndarray:
    """``x`` (L, D) with both seams of eq. (1) inertialized: X[0] = A[leave] and X[L-1] = B[enter],
    and the velocities there A's and B's, the offsets decaying over ``blend`` frames (at most L - 1:
    each seam's offset is gone by the other seam, which a longer decay would move off its clip)."""
    if blend <= 0:
        return x.copy()
    L = len(x)
    blend = min(blend, L - 1)
    t = np.arange(L)
    v_b = b[enter + 1] - b[enter] if enter + 1 < len(b) else b[enter] - b[enter - 1]
    start = quintic_offset(a[leave] - x[0], _velocity(a, leave) - (x[1] - x[0]), blend, t)
    end = quintic_offset(b[enter] - x[-1], (x[-1] - x[-2]) - v_b, blend, t)[::-1]  # backwards from L - 1
    return x + start + end


def first_frame(T: int, L: int, edge: int) -> int:
    """The generated frame a transition of L frames starts at: the clip's middle, at most ``edge``
    frames in (a transition of the whole clip starts at 0)."""
    return min(edge, (T - L) // 2)


def repair_edges(x: np.ndarray, first: int, T: int, edge: int) -> np.ndarray:
    """``x`` (L, D), generated frames first..first+L-1 of a T-frame clip, with the frames among the
    clip's first and last ``edge`` replaced by constant-velocity extrapolation of the two frames next
    to them (unchanged where fewer than two frames would be left)."""
    L = len(x)
    n0, n1 = max(0, edge - first), max(0, first + L - (T - edge))  # edge frames at X's start and end
    if L - n0 - n1 < 2:
        return x.copy()
    out = x.copy()
    t = np.arange(L)[:, None]
    if n0:
        out[:n0] = x[n0] + (t[:n0] - n0) * (x[n0 + 1] - x[n0])
    if n1:
        e = L - n1 - 1  # last frame kept
        out[e + 1:] = x[e] + (t[e + 1:] - e) * (x[e] - x[e - 1])
    return out


def low_pass(x: np.ndarray, sigma: float) -> np.ndarray:
    """``x`` (L, D) filtered in time by a Gaussian of std ``sigma`` frames (ends held; < 0.05, a copy: scipy's 1/0)."""
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(x, sigma, axis=0, mode="nearest") if sigma >= 0.05 else x.copy()


def _leg_channels(spec: FeatureSpec) -> list[int]:
    """Feature channels of the joints leg IK turns (upper leg, lower leg, foot of each leg)."""
    from dcmm.cleanup import find_leg_chains

    names = spec.skeleton.names
    return sorted(i for c in find_leg_chains(spec.skeleton) for j in (c.hip, c.knee, c.ankle)
                  for i in spec.joint_channels(names[j]))


def pin_feet(spec: FeatureSpec, x: np.ndarray, a: np.ndarray, leave: int, b: np.ndarray, enter: int,
             context: int = 3) -> np.ndarray:
    """Transition ``x`` (L, D) of eq. (1) with its planted feet pinned (leg IK) on frames 1..L-2.

    The motion A[leave - context:leave] ++ X ++ B[enter + 1:enter + 1 + context] is cleaned with
    X[0] (= A[leave]), X[L-1] (= B[enter]) and the context fixed, so a foot planted at A's end stays
    where A left it, one planted at B's start is already where B puts it, and one planted through
    the whole transition goes from one to the other at constant speed
    (:func:`dcmm.cleanup.clean_foot_contacts_within`). Only the legs' channels change."""
    from dcmm.cleanup import clean_foot_contacts_within
    from dcmm.features import decode_normalised

    L = len(x)
    if L < 3:
        return x.copy()
    c0 = min(context, leave)
    w = np.concatenate([a[leave - c0:leave], x, b[enter + 1:enter + 1 + context]])
    lrot, lpos = decode_normalised(spec, w)
    new, _ = clean_foot_contacts_within(spec.skeleton, lrot, lpos, spec.fps, c0 + 1, c0 + L - 1)
    return legs_onto(spec, x, new[c0:c0 + L], lrot[c0:c0 + L], lpos[c0:c0 + L])  # X's frames


def legs_onto(spec: FeatureSpec, x: np.ndarray, new: np.ndarray, lrot: np.ndarray, lpos: np.ndarray) -> np.ndarray:
    """``x`` (L, D) normalised, decoded as ``lrot, lpos``, with the legs' channels of each frame whose
    local rotations leg IK changed (``new`` (L, J, 4)) encoded from ``new``; the others bit for bit."""
    from dcmm.features import encode_raw

    raw = encode_raw(spec, new, lpos)[0][:, spec.keep]  # (L, D) unscaled
    if spec.rotation == "euler":  # back onto x's branch of each angle (encoding picks the window's own)
        raw += 2 * np.pi * np.round((spec.denormalise(x) - raw) / (2 * np.pi))
    out = x.copy()
    moved = np.flatnonzero((new != lrot).any(axis=(1, 2)))  # frames IK changed
    legs = _leg_channels(spec)
    out[np.ix_(moved, legs)] = spec.normalise(raw)[np.ix_(moved, legs)]
    return out


def finish(spec: FeatureSpec, raw: np.ndarray, first: int, T: int, a: np.ndarray, leave: int, b: np.ndarray,
           enter: int, cfg: TransitionConfig) -> np.ndarray:
    """The transition X (L, D) made of ``raw``, generated frames first..first+L-1 of a T-frame clip:
    steps 1-4 of the module docstring (edges, low-pass, inertialization, planted feet)."""
    x = low_pass(repair_edges(raw, first, T, cfg.edge), cfg.smooth)  # steps 1 and 2
    x = inertialize(x, a, leave, b, enter, cfg.blend)  # step 3
    return pin_feet(spec, x, a, leave, b, enter) if cfg.pin_feet else x  # step 4


def transition_keys(a: np.ndarray, leave: int, b: np.ndarray, enter: int, L: int, k: int) -> list:
    """Timed keys: frames 0..k-1 of the transition are A[leave:leave+k], frames L-k..L-1 are
    B[enter-k+1:enter+1]."""
    from dcmm.search import Key

    head = [Key(pose=np.asarray(a[leave + f], float), frame=f, label=f"A {leave + f}") for f in range(k)]
    tail = [Key(pose=np.asarray(b[enter - k + 1 + f], float), frame=L - k + f, label=f"B {enter - k + 1 + f}")
            for f in range(k)]
    return head + tail


def search_transition(G: torch.nn.Module, spec: FeatureSpec, a: np.ndarray, b: np.ndarray,
                      cfg: TransitionConfig | None = None) -> Transition:
    """The searched, inertialized transition from clip ``a`` to clip ``b`` (T, D) (module docstring)."""
    cfg = TransitionConfig() if cfg is None else cfg
    from dcmm.paths import decode_latents
    from dcmm.search import method_config, pose_error_deg, search_keys

    T = G.cfg.frames
    if a.shape[0] != T or b.shape[0] != T:
        raise InputError(f"clips to join must have the model's {T} frames, not {a.shape[0]} and {b.shape[0]}")
    L, leave, enter = resolve(replace(cfg, via="search"), T)
    first = first_frame(T, L, cfg.edge)
    keys = [replace(k, frame=k.frame + first) for k in transition_keys(a, leave, b, enter, L, cfg.match)]
    search = method_config(cfg.method, seed=cfg.seed)
    r = search_keys(G, spec, keys, search)
    z, detail = r.z, r.detail
    if cfg.feet > 0 and cfg.feet_steps > 0:
        z = refine_feet(G, spec, keys, z, detail, cfg.feet, cfg.feet_steps, cfg.feet_lr, search.prior)
    clip = decode_latents(G, z, detail)[0].astype(np.float64)  # (T, D)
    err = np.mean([pose_error_deg(spec, clip[k.frame], k.pose) for k in keys])
    raw = clip[first:first + L]
    x = finish(spec, raw, first, T, a, leave, b, enter, cfg)
    return Transition(clip=x, leave=leave, enter=enter, z=z, key_error_deg=float(err), raw=raw, first=first)


def foot_skate(clips: torch.Tensor, positions, feet: list[int], fps: float, height: float = 5.0,
               speed: float = 15.0) -> torch.Tensor:
    """Differentiable foot skating of clips (B, T, D): the mean over steps and foot points of
    w_t w_{t+1} (v_t / speed)^2, where v_t is the point's horizontal speed (cm/s) and
    w = sigmoid((floor + height - y) / 1 cm) says it is low (floor: the lowest foot point over the
    clip, as :func:`dcmm.cleanup.detect_contacts` measures it). ``positions``: a
    :class:`dcmm.features_torch.PositionDecoder`."""
    pos = positions(clips, None, feet)  # (B, T, F, 3)
    y = pos[..., 1]
    floor = y.amin(dim=(1, 2), keepdim=True).detach()
    low = torch.sigmoid((floor + height - y) / 1.0)  # (B, T, F)
    v = (pos[:, 1:, :, [0, 2]] - pos[:, :-1, :, [0, 2]]).norm(dim=-1) * fps  # (B, T-1, F)
    return (low[:, 1:] * low[:, :-1] * (v / speed) ** 2).mean()


def refine_feet(G: torch.nn.Module, spec: FeatureSpec, keys: list, z: np.ndarray, detail: np.ndarray | None,
                weight: float, steps: int, lr: float, prior: float) -> np.ndarray:
    """z after Adam on the key objective plus ``weight`` x :func:`foot_skate` (generated clips slide
    their feet in about half of their frames; real motion in a fifth): the best z by that loss,
    projected onto the latent sphere."""
    from dcmm.cleanup import CleanupConfig, find_leg_chains
    from dcmm.search import KeyObjective, channel_weights
    from dcmm.features_torch import PositionDecoder
    from dcmm.models import project_latent

    chains = find_leg_chains(spec.skeleton)
    feet = [c.ankle for c in chains] + [c.toe for c in chains if c.toe >= 0]
    if not feet:
        return z
    obj = KeyObjective(G, keys, channel_weights(spec, "normalised"), prior, spec)
    positions = PositionDecoder(spec)
    d = None if detail is None else torch.tensor(np.asarray(detail)[None], dtype=torch.float32)
    zt = torch.tensor(np.asarray(z)[None], dtype=torch.float32, requires_grad=True)
    opt = torch.optim.Adam([zt], lr=lr)
    best, best_z = math.inf, np.asarray(z)
    for _ in range(steps):
        _, total, clips, _ = obj(zt, detail=d)
        loss = total[0] + weight * foot_skate(clips, positions, feet, spec.fps, CleanupConfig().contact_height)
        if float(loss.detach()) < best:
            best, best_z = float(loss.detach()), zt.detach()[0].numpy().astype(np.float64)
        (zt.grad,) = torch.autograd.grad(loss, zt)  # gradient on z only: the generator's weights stay as they are
        opt.step()
    return project_latent(torch.tensor(best_z[None]))[0].numpy()


def make_transition(G: torch.nn.Module, spec: FeatureSpec, z0: np.ndarray, z1: np.ndarray,
                    d0: np.ndarray | None = None, d1: np.ndarray | None = None,
                    cfg: TransitionConfig | None = None) -> Transition:
    """The transition from latent z0's clip to z1's (with detail codes, if any) made ``cfg.via``."""
    cfg = TransitionConfig() if cfg is None else cfg
    from dcmm.paths import decode_latents, transition

    T = G.cfg.frames
    L, leave, enter = resolve(cfg, T)
    if cfg.via == "search":
        a, b = decode_latents(G, z0, d0)[0].astype(np.float64), decode_latents(G, z1, d1)[0].astype(np.float64)
        return search_transition(G, spec, a, b, cfg)
    if cfg.via == "paper":
        x = transition(G, z0, z1, d0, d1)
    elif cfg.via == "eased":
        x = eased_transition(G, z0, z1, d0, d1)
    else:
        x = path_transition(G, z0, z1, d0, d1, cfg.path_steps, cfg.path_lr)
    return Transition(clip=np.asarray(x, np.float64), leave=leave, enter=enter)


# ---- long motions -------------------------------------------------------------------------------


def compose(G: torch.nn.Module, spec: FeatureSpec, latents: list[np.ndarray], hold: list[bool] | None = None,
            details: list[np.ndarray | None] | None = None,
            cfg: TransitionConfig | None = None) -> tuple[np.ndarray, list[int]]:
    """One long motion through segment latents z_1..z_n joined by searched transitions (eq. (1) at
    each join), and the frames where each seam falls (the first frame after a join).

    Segment i plays frames [enter_{i-1} + 1, leave_i) of its clip. ``hold[i]``: its whole clip but
    its edge frames (leave = T - match - edge, enter = match - 1 + edge); otherwise it is passed
    through: the first segment is left at frame 0, the last entered at frame T - 1 (as the paper's
    transitions), a middle one entered at match - 1 + edge and left at once. ``cfg.via`` must be
    "search"; :func:`dcmm.timeline.compose` is the paper's.
    """
    cfg = TransitionConfig() if cfg is None else cfg
    if not latents:
        raise ValueError("a timeline needs at least one segment")
    if cfg.via != "search":
        raise ValueError(f"compose joins clips by searched transitions; --via {cfg.via} is dcmm.timeline.compose's")
    from dcmm.paths import decode_latents

    T, k, e, n = G.cfg.frames, cfg.match, cfg.edge, len(latents)
    hold = hold or [False] * n
    details = details or [None] * n
    clips = [decode_latents(G, z, d)[0].astype(np.float64) for z, d in zip(latents, details)]
    if n == 1:
        return clips[0], []
    parts, seams, start, at = [], [], 0, 0
    for i in range(n - 1):
        leave = T - k - e if hold[i] else (0 if i == 0 else start)
        nxt_hold = hold[i + 1]
        enter = k - 1 + e if nxt_hold or i + 1 < n - 1 else T - 1
        tr = search_transition(G, spec, clips[i], clips[i + 1],
                               replace(cfg, leave=leave, enter=enter, frames=None, seed=cfg.seed + i))
        parts += [clips[i][start:leave], tr.clip]
        at += leave - start
        seams.append(at)
        at += len(tr.clip)
        seams.append(at)
        start = enter + 1
    parts.append(clips[-1][start:])
    return np.concatenate(parts), [s for s in seams if 0 < s < at + T - start]
