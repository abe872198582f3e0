"""The key-pose objective (paper 4.2) and the ordering of keys in time.

    z* = argmin_z  sum_k  min_f || W m_k (G_f(z) - P_k) ||  (+ prior * (|z| - sqrt(N))^2)

``W`` weights channels (:func:`channel_weights`): ``"normalised"`` is the paper's plain norm in the
[-1, 1] feature space; ``"degrees"`` scales each channel by its degrees per normalised unit, so that
the error is an RMS joint-angle error in degrees. ``m_k`` is key k's channel mask (partial keys). A
joint-position key contributes ``position_weight`` times its distance in cm. With ``ordered`` the free
keys land at increasing frames in the order given (:func:`ordered_landing`, an exact dynamic
programme), and a free pose key never on a timed pose key's frame, instead of each at its nearest
frame (the paper's).
"""
from __future__ import annotations

import math
import sys

import numpy as np
import torch

from dcmm.errors import InputError
from dcmm.features import FeatureSpec
from dcmm.models import Decoder
from dcmm.search.keys import Key
from dcmm.search.warp import output_frame

MAX_KEYS = 64  # keys of one search (or the clip's frames, for transitions' matched frames): each sizes the screen


def channel_weights(spec: FeatureSpec, weighting: str) -> np.ndarray:
    """(D,) weights W of the objective."""
    if weighting == "normalised":
        return np.ones(spec.dim)
    if weighting == "degrees":
        # Degrees (angles) or cm (root velocity, height) per normalised unit; / sqrt(D) makes the
        # norm an RMS over channels, so the objective reads as an RMS error in degrees.
        return spec.channel_scale() / math.sqrt(spec.dim)
    raise InputError(f"weighting must be 'normalised' or 'degrees', not {weighting!r}")


class KeyObjective:
    """Batched objective over latents: sum_k min_f || W m_k (G_f(z) - P_k) || (+ prior)."""

    def __init__(self, G: Decoder, keys: list[Key], weights: np.ndarray, prior: float,
                 spec: FeatureSpec | None = None, position_weight: float = 0.05, ordered: bool = False):
        if not keys:
            raise InputError("give at least one key pose")
        D = len(weights)
        T = G.frames
        if len(keys) > max(MAX_KEYS, T):
            raise InputError(f"{len(keys)} keys; one search takes at most {max(MAX_KEYS, T)} (one clip of {T} frames)")
        for k in keys:
            if k.pose is None:
                if k.joint is None or np.shape(k.position) != (3,):
                    raise InputError(f"key {k.label!r}: a joint-position key needs a joint and an (x, y, z) position")
                if spec is not None and k.joint not in spec.skeleton.names:
                    raise InputError(f"key {k.label!r}: no joint {k.joint!r}; joints are {spec.skeleton.names}")
            elif np.shape(k.pose) != (D,):
                raise InputError(f"key {k.label!r} has {np.size(k.pose)} values; the model's poses have {D}")
            if k.mask is not None and np.shape(k.mask) != (D,):
                raise InputError(f"key {k.label!r}: its mask has {np.size(k.mask)} values; the model's poses have {D}")
            if k.frame is not None and not 0 <= k.frame < T:
                raise InputError(f"key {k.label!r}: frame {k.frame} is outside the clip (0..{T - 1})")
        # The prior keeps z near DCMM's latent sphere; codes of other decoders (the Motion Manifold
        # baseline) have no sphere, so it does not apply to them.
        self.G, self.N = G, G.latent_dim
        self.prior = prior if G.spherical else 0.0
        self.pose_keys = [i for i, k in enumerate(keys) if k.pose is not None]
        self.pos_keys = [i for i, k in enumerate(keys) if k.pose is None]
        poses = [keys[i].pose for i in self.pose_keys] or [np.zeros(D)]
        self.P = torch.tensor(np.stack(poses), dtype=torch.float32)  # (Kp, D)
        masks = np.stack([np.ones(D) if keys[i].mask is None else keys[i].mask for i in self.pose_keys] or [np.ones(D)])
        self.W = torch.tensor(masks * weights, dtype=torch.float32)  # (Kp, D)
        if self.pos_keys:
            if spec is None:
                raise ValueError("joint-position keys need the model's feature spec")
            from dcmm.features_torch import PositionDecoder

            self.decoder = PositionDecoder(spec)
            self.pos_joints = [spec.skeleton.index(keys[i].joint) for i in self.pos_keys]
            # Timed position keys need forward kinematics at their own frames only (much cheaper).
            pos_frames = [keys[i].frame for i in self.pos_keys]
            self.pos_frames = None if None in pos_frames else sorted(set(pos_frames))
            self.pos_slot = None if self.pos_frames is None else [self.pos_frames.index(f) for f in pos_frames]
            self.targets = torch.tensor(np.stack([keys[i].position for i in self.pos_keys]), dtype=torch.float32)
            self.position_weight = position_weight
        self.timed = [k.frame for k in keys]
        self.frame_mask = torch.zeros(len(keys), T)  # (K, T): +inf where a timed key may not land
        for i, f in enumerate(self.timed):
            if f is not None:
                self.frame_mask[i] = float("inf")
                self.frame_mask[i, f] = 0.0
        # Ordered keys: the free keys land at increasing frames in the order given (equal only for
        # keys of one group, e.g. one source frame); timed keys keep their own frames, exempt.
        self.ordered = ordered
        self.free = [i for i, k in enumerate(keys) if k.frame is None]
        self.tie = free_key_ties(keys)
        if ordered:
            check_key_order(keys, T)
            # Nor may a free pose key land where a timed one holds channels it also counts (a compose's
            # continuity keys, a key given @FRAME): no pose meets two keys at one frame.
            for i in self.free:
                for k in keys:
                    if k.frame is not None and _share_channels(keys[i], k, D) and (k.group is None
                                                                                  or k.group != keys[i].group):
                        self.frame_mask[i, k.frame] = float("inf")

    def landing(self, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K) distance of each key at its landing frame and (B, K) those frames: the nearest frame
        per key (the paper), or with ``ordered`` the best frames f_1 <= f_2 <= ... of the free keys
        in their order (timed keys at their frames)."""
        if not (self.ordered and len(self.free) > 1):
            best = d.min(dim=-1)
            return best.values, best.indices
        with torch.no_grad():  # the frames are discrete: no autograd graph through the programme (2 ms a step)
            frames = d.argmin(dim=-1)
            free_d, frames[:, self.free] = ordered_landing(d[:, self.free], self.tie)
        per_key = d.gather(2, frames[:, :, None])[:, :, 0]  # (B, K), differentiable
        infeasible = torch.isinf(free_d).any(dim=-1, keepdim=True)
        return torch.where(infeasible, torch.full_like(per_key, float("inf")), per_key), frames

    def distances(self, clips: torch.Tensor) -> torch.Tensor:
        """(B, K, T) weighted distance of every frame to every key (poses, then joint positions)."""
        B, T, _ = clips.shape
        d = clips.new_zeros(B, len(self.timed), T)
        if self.pose_keys:
            diff = clips[:, None, :, :] - self.P[None, :, None, :]  # (B, Kp, T, D)
            d[:, self.pose_keys] = (diff * self.W[None, :, None, :]).pow(2).sum(-1).clamp_min(1e-12).sqrt()
        if self.pos_keys:
            pos = self.decoder(clips, self.pos_frames, self.pos_joints)  # (B, T or F, Kq, 3)
            dist = (pos - self.targets[None, None]).pow(2).sum(-1).clamp_min(1e-12).sqrt()  # (B, T or F, Kq)
            if self.pos_frames is None:
                d[:, self.pos_keys] = self.position_weight * dist.transpose(1, 2)
            else:  # each timed key's distance at its frame (the frame mask makes the other frames +inf)
                at = dist[:, self.pos_slot, torch.arange(len(self.pos_keys))]  # (B, Kq)
                frames = torch.tensor([self.timed[i] for i in self.pos_keys])
                d[:, torch.tensor(self.pos_keys), frames] = self.position_weight * at
        return d + self.frame_mask

    def __call__(self, z: torch.Tensor, detail: torch.Tensor | None = None):
        clips = self.G(z) if detail is None else self.G(z, detail=detail)  # (B, T, D)
        d = self.distances(clips)
        per_key = self.landing(d)[0]  # (B, K)
        err = per_key.sum(-1)  # (B,)
        prior = self.prior * (z.norm(dim=-1) - math.sqrt(self.N)) ** 2
        return err, err + prior, clips, d


def _share_channels(a: Key, b: Key, D: int) -> bool:
    """Whether two pose keys count a channel in common (position keys share none with anything)."""
    if a.pose is None or b.pose is None:
        return False
    ma = np.ones(D, bool) if a.mask is None else np.asarray(a.mask) > 0
    mb = np.ones(D, bool) if b.mask is None else np.asarray(b.mask) > 0
    return bool((ma & mb).any())


def free_key_ties(keys: list[Key]) -> list[bool]:
    """For the free keys (no frame), in order: whether each may land on the previous one's frame
    (both of one group, e.g. one source frame)."""
    free = [k for k in keys if k.frame is None]
    return [m > 0 and k.group is not None and k.group == free[m - 1].group for m, k in enumerate(free)]


def check_timed_keys(keys: list[Key], D: int, out_fps: float | None = None, fps: float | None = None) -> None:
    """InputError if two timed pose keys counting a channel in common hold at one frame (of the model's clip,
    or given ``out_fps``, of the output at that rate): no pose meets both, and one was missed without a word."""
    at = (lambda f: f) if out_fps is None else (lambda f: output_frame(f, fps, out_fps, sys.maxsize))  # as the warp
    timed = [k for k in keys if k.frame is not None and k.pose is not None]
    for i, a in enumerate(timed):
        for b in timed[i + 1:]:
            if at(a.frame) == at(b.frame) and (a.group is None or a.group != b.group) and _share_channels(a, b, D):
                where = f"frame {a.frame}" if out_fps is None else f"output frame {at(a.frame)} at {out_fps:g} fps"
                raise InputError(f"keys {a.label} and {b.label} both hold at {where} and count the same joints: no "
                                 "pose meets both; move one (@FRAME), key other joints (--joints) or raise --fps")


def check_key_order(keys: list[Key], frames: int) -> None:
    """InputError unless the free keys can land at increasing frames of 0..frames-1 in the order
    given (keys of one group may share one), as an ordered search needs; timed keys are exempt."""
    free = [k for k in keys if k.frame is None]
    if len(free) > 1 and not torch.isfinite(ordered_landing(torch.zeros(1, len(free), frames),
                                                            free_key_ties(keys))[0].sum()):
        raise InputError(f"ordered keys need {len(free)} increasing frames of 0..{frames - 1} (keys of one "
                         "source frame may share one): these keys cannot appear in the order given; give "
                         "fewer keys or search in any order (--any-order)")


def ordered_landing(d: torch.Tensor, tie: list[bool] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """For distances d (B, K, T) of K keys to T frames: the frames f_1 <= ... <= f_K minimising
    sum_k d[k, f_k] (dynamic programming over prefix minima, exact), where f_{k-1} = f_k is allowed
    only when ``tie[k]`` (key k may share key k-1's frame: one source frame; default: never), as
    (B, K) distances at those frames (+inf everywhere when no such assignment exists) and (B, K) frames."""
    B, K, T = d.shape
    tie = tie or [False] * K
    inf = d.new_full((B, 1), float("inf"))
    acc, back = d[:, 0], []  # acc[b, f]: best total of keys 0..k with key k at frame f
    for k in range(1, K):
        best, where = torch.cummin(acc, dim=-1)  # over frames <= f
        if tie[k]:  # key k may land on key k-1's frame
            back.append(where)
            acc = d[:, k] + best
        else:  # strictly later: over frames < f
            back.append(torch.cat([where.new_zeros(B, 1), where[:, :-1]], dim=-1))
            acc = d[:, k] + torch.cat([inf, best[:, :-1]], dim=-1)
    f = acc.argmin(dim=-1)
    frames = [f]
    for k in range(K - 1, 0, -1):
        f = back[k - 1].gather(1, f[:, None])[:, 0]
        frames.append(f)
    frames = torch.stack(frames[::-1], dim=1)  # (B, K)
    per_key = d.gather(2, frames[:, :, None])[:, :, 0]
    infeasible = ~torch.isfinite(acc.min(dim=-1).values)
    return torch.where(infeasible[:, None], torch.full_like(per_key, float("inf")), per_key), frames


def pose_error_deg(spec: FeatureSpec, pose: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean absolute joint-angle difference in degrees between two normalised poses (D,), over the
    angle channels that ``mask`` counts (all when None); 0 when it counts none."""
    m = np.ones(spec.dim, bool) if mask is None else np.asarray(mask) > 0
    m &= np.array([spec.is_angle(n) for n in spec.names])
    return float(np.mean(np.abs(pose - target)[m] * spec.channel_scale()[m])) if m.any() else 0.0
