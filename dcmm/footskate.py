"""A differentiable foot-skating penalty for generated clips: a term of the generator's loss beyond
the paper (``dcmm train --foot-weight``; off by default).

The same notion of skating as :func:`dcmm.evaluate.foot_sliding_fraction` (through
:func:`dcmm.cleanup.sliding_frames`), made soft so that it has a gradient: a foot's planted point
(ankle, or toe where the heel is lifted) that is low above its floor should not move horizontally
faster than ``slide_speed``. The metric's hard thresholds become sigmoids (``softness`` cm of height,
5x that in cm/s of speed); the contact weights are held constant (detached), so the penalty slows
planted feet instead of lifting them or speeding them past the contact threshold. The root's own
travel (its velocity and turning channels) is held constant too: with it free, a generator met the
penalty by walking slower (mean root speed 50.5 -> 42.8 cm/s in 5,000 steps, real 56.7, and FD rose
96 -> 148), where real feet stay planted by the legs' rotations while the body moves on.

``loss = mean over clips, frames and feet of  w_low * w_slow * relu(speed - slide_speed) / 100 cm/s``

with ``w_low = sigmoid((contact_height - height) / softness)`` and
``w_slow = sigmoid((contact_speed - speed) / (5 softness))``. On 200 test windows of the shared data
it is 0.010 (foot sliding fraction 0.10), on 200 clips of a wide generator 0.043 (0.53).
"""
from __future__ import annotations

import torch

from dcmm.cleanup import CleanupConfig, find_leg_chains
from dcmm.errors import InputError
from dcmm.features import FeatureSpec
from dcmm.features_torch import PositionDecoder

SPEED_SCALE = 100.0  # cm/s: the penalty's unit of excess speed
TRAVEL_CHANNELS = ("vel_x", "vel_z", "yaw_rate")  # the root's travel over the ground
SPEED_SOFTNESS = 5.0  # cm/s per cm of ``softness``: how soft the "slow" threshold is


class FootSkating(torch.nn.Module):
    """``forward(x (B, T, D) normalised) -> 0-d`` soft foot-skating penalty (see the module's text)."""

    def __init__(self, spec: FeatureSpec, slide_speed: float = 15.0, cfg: CleanupConfig | None = None,
                 softness: float = 1.0):
        super().__init__()
        chains = find_leg_chains(spec.skeleton)
        if not chains:
            raise InputError(f"the foot-skating loss needs legs (joints named '*foot*' with two ancestors); "
                             f"this skeleton has none ({spec.skeleton.names[:4]}...)")
        cfg = cfg if cfg is not None else CleanupConfig()
        self.ankles = [c.ankle for c in chains]
        self.toes = [c.toe if c.toe >= 0 else c.ankle for c in chains]  # no toe joint: the ankle alone is planted
        self.decoder = PositionDecoder(spec)
        self.fps, self.slide_speed, self.softness = float(spec.fps), float(slide_speed), float(softness)
        self.contact_height, self.pivot_margin = cfg.contact_height, cfg.toe_pivot_margin
        self.contact_speed = cfg.contact_speed
        travel = torch.zeros(spec.dim, dtype=torch.bool)
        for name in TRAVEL_CHANNELS:
            if f"root.{name}" in spec.names:
                travel[spec.channel(f"root.{name}")] = True
        self.register_buffer("travel", travel)  # (D,) channels whose gradient the penalty leaves alone

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = len(self.ankles)
        x = torch.where(self.travel, x.detach(), x)  # the root travels as it will; the legs must keep up
        p = self.decoder(x, joints=self.ankles + self.toes)  # (B, T, 2n, 3)
        with torch.no_grad():  # which point is planted, and how low: weights, not targets
            y = p[..., 1]
            ankle_h = y[..., :n] - y[..., :n].amin(dim=(1, 2), keepdim=True)  # above the floor of both ankles
            toe_h = y[..., n:] - y[..., n:].amin(dim=(1, 2), keepdim=True)  # (B, T, n) each, as the metric
            on_toe = torch.sigmoid((ankle_h - toe_h - self.pivot_margin) / self.softness)  # heel lifted
            low = torch.sigmoid((self.contact_height - torch.lerp(ankle_h, toe_h, on_toe)) / self.softness)
        speed = _horizontal_speed(p, self.fps)  # (B, T, 2n)
        planted_speed = torch.lerp(speed[..., :n], speed[..., n:], on_toe)
        slow = torch.sigmoid((self.contact_speed - planted_speed.detach()) / (self.softness * SPEED_SOFTNESS))
        excess = torch.relu(planted_speed - self.slide_speed) / SPEED_SCALE
        return (low * slow * excess).mean()


def _horizontal_speed(p: torch.Tensor, fps: float) -> torch.Tensor:
    """(B, T, K) horizontal speed of positions ``(B, T, K, 3)``, central differences inside, one-sided
    at the ends (as ``numpy.gradient`` in :func:`dcmm.cleanup.horizontal_speed`)."""
    (grad,) = torch.gradient(p[..., [0, 2]], dim=1)
    return torch.sqrt(grad.pow(2).sum(-1) + 1e-12) * fps
