"""Networks: the DCMM generator and discriminator (paper section 3) and the Motion Manifold
autoencoder of Holden et al. 2016 (the paper's baseline, built as published; README "Evaluation").

Tensors follow PyTorch's 1-D convolution layout: ``(B, C, T)`` with the pose axis as channels.

Latent space. Pixel normalisation right after the first stage would make the generator almost
blind to |z|, so we decide it explicitly: z is projected onto the sphere of radius sqrt(N)
(``project_latent``) before the first stage. A standard normal z lies near that sphere anyway
(|z| ~ 7 for N = 50); search, interpolation and sampling all work with projected latents.

Decoders. What the search, interpolation and transitions need of a network that turns latents into
clips is declared once, by :class:`Decoder`: the DCMM generator, the Motion Manifold's decoder
(:class:`ManifoldDecoder`) and the ONNX runtime's generator (:class:`dcmm.export.OnnxGenerator`)
each say what they offer (a latent sphere, a detail code) instead of being probed for it.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import Enum
from typing import Protocol, runtime_checkable

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.nn.utils.parametrizations import spectral_norm

from dcmm.errors import InputError


class ModelKind(str, Enum):
    """What a model file holds (its ``kind``; the value is what the file stores)."""

    DCMM = "dcmm"  # the GAN generator: latent (B, N) -> clip (B, T, D)
    MOTION_MANIFOLD = "motion-manifold"  # the Holden et al. 2016 autoencoder (the paper's baseline)
    MOTION_ENCODER = "motion-encoder"  # the evaluation's feature extractor: generates nothing

    def __str__(self) -> str:  # messages and f-strings show the stored name: "dcmm", not ModelKind.DCMM
        return self.value


@runtime_checkable
class Decoder(Protocol):
    """A network that decodes latents into clips, as the search and the latent paths use it.

    ``latent_dim``: N, the size of a latent; ``frames``: T, the clip length; ``spherical``: latents
    live on the sphere |z| = sqrt(N) (they are projected there, and the search's prior applies);
    ``detail_shape``: (C, T) of the detail code the decoder accepts, or None when it has none.
    Calling it maps latents (B, N) (and detail codes (B, C, T) or (C, T)) to clips (B, T, D).
    """

    @property
    def latent_dim(self) -> int: ...

    @property
    def frames(self) -> int: ...

    @property
    def spherical(self) -> bool: ...

    @property
    def detail_shape(self) -> tuple[int, int] | None: ...

    def __call__(self, z: torch.Tensor, detail: torch.Tensor | None = None) -> torch.Tensor: ...


class ConfigSizes:
    """A decoder's ``latent_dim`` and ``frames`` (:class:`Decoder`), read from its ``cfg``."""

    cfg: "GeneratorConfig | DecoderConfig"

    @property
    def latent_dim(self) -> int:
        return self.cfg.latent_dim

    @property
    def frames(self) -> int:
        return self.cfg.frames


@dataclass
class GeneratorConfig:
    latent_dim: int = 50  # N in the paper
    frames: int = 30  # window length T (3 s at 10 fps)
    pose_dim: int = 62  # filled from the dataset
    widths: tuple[int, ...] = (128, 128, 96, 96, 64)  # channels of stages 1-5; stage 6 -> pose_dim
    kernel: int = 3  # temporal kernel of stages 2-6
    slope: float = 0.2  # LeakyReLU negative slope
    smooth: float = 0.0  # sigma (frames) of a fixed Gaussian low-pass on the output along time; 0 = off


@dataclass
class DiscriminatorConfig:
    frames: int = 30
    pose_dim: int = 62
    widths: tuple[int, ...] = (64, 128, 128)  # one strided conv per width (stride 2 along time)
    slope: float = 0.2
    minibatch_std: bool = True  # Karras et al. 2018: a batch-statistics feature against mode collapse
    mbstd_group: int = 0  # clips per minibatch-std group (Karras et al. 2020 use 4); 0 = the whole batch


def stage_lengths(frames: int) -> list[int]:
    """Time length after each of the 6 generator stages, e.g. 30 -> [4, 8, 15, 30, 30, 30]."""
    return [math.ceil(frames / 8), math.ceil(frames / 4), math.ceil(frames / 2), frames, frames, frames]


def project_latent(z: torch.Tensor) -> torch.Tensor:
    """Project latents ``(..., N)`` onto the sphere of radius sqrt(N) (the model's latent space)."""
    n = z.shape[-1]
    return z * (math.sqrt(n) / z.norm(dim=-1, keepdim=True).clamp_min(1e-8))


def gaussian_kernel(sigma: float, truncate: float = 4.0) -> torch.Tensor:
    """(2r + 1,) float64 normalised Gaussian taps of ``sigma`` frames, radius ``int(truncate * sigma + 0.5)``
    (scipy's ``gaussian_filter1d``)."""
    r = int(truncate * sigma + 0.5)
    t = torch.arange(-r, r + 1, dtype=torch.float64)
    w = torch.exp(-0.5 * (t / sigma) ** 2)
    return w / w.sum()


def gaussian_lowpass(x: torch.Tensor, sigma: float, kernel: torch.Tensor | None = None) -> torch.Tensor:
    """``x`` (B, C, T) filtered along time by a normalised Gaussian of ``sigma`` frames, edges
    replicated: ``scipy.ndimage.gaussian_filter1d(x, sigma, axis=-1, mode="nearest")`` in torch (so
    that it is differentiable and exports to ONNX). ``kernel`` (C, 1, K): the taps already made."""
    if kernel is None:
        kernel = gaussian_kernel(sigma).to(x.dtype).to(x.device).repeat(x.shape[1], 1, 1)
    r = (kernel.shape[-1] - 1) // 2
    return F.conv1d(F.pad(x, (r, r), mode="replicate"), kernel, groups=kernel.shape[0])


class PixelNorm(nn.Module):
    """Pixelwise feature-vector normalisation (Karras et al. 2018): unit RMS over channels per frame."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, T)
        return x * torch.rsqrt(x.pow(2).mean(dim=1, keepdim=True) + 1e-8)


class Generator(ConfigSizes, nn.Module):
    """z (B, N) -> motion (B, T, D) in [-1, 1] through 6 stages (paper section 3.1).

    With the defaults (N = 50, T = 30, D = 62, widths 128/128/96/96/64, kernel 3):
      z            (B, 50)       -> project onto |z| = sqrt(50), view as (B, 50, 1)
      stage 1      (B, 128, 4)   ConvTranspose1d(50, 128, kernel 4): expands time and channels
      stage 2      (B, 128, 8)   linear upsample to 8, Conv1d(128, 128, 3)
      stage 3      (B, 96, 15)   linear upsample to 15, Conv1d(128, 96, 3)    (channel step 1)
      stage 4      (B, 96, 30)   linear upsample to 30, Conv1d(96, 96, 3)
      stage 5      (B, 64, 30)   Conv1d(96, 64, 3)                            (channel step 2)
      stage 6      (B, 62, 30)   Conv1d(64, 62, 3), tanh; returned as (B, 30, 62)
    (170k parameters; the 686k-parameter 256/256/128/128/64, kernel 5 variant trains at 4.5 steps/s
    on one core of the project's CPU against 9.0: see benchmarks/train_speed.py and the README.)
    LeakyReLU and pixel norm follow every stage but the last. Linear upsampling plus convolution
    instead of transposed convolutions avoids checkerboard artefacts. ``cfg.smooth`` > 0 low-passes
    the output along time (:func:`gaussian_lowpass`, no weights): the generators' excess jerk is
    energy at the top of the 10 fps band that the Frechet distance does not see (checkpoints/README.md).
    """

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        # a model file's settings are input like any other (NaN fails the range too)
        if not isinstance(cfg.smooth, (int, float)) or not 0 <= cfg.smooth <= cfg.frames:
            raise InputError(f"output smoothing sigma must be 0 or more and at most the window's {cfg.frames} "
                             f"frames, not {cfg.smooth}")
        self.cfg = cfg
        w, k = cfg.widths, cfg.kernel
        self.lengths = stage_lengths(cfg.frames)
        self.stage1 = nn.ConvTranspose1d(cfg.latent_dim, w[0], kernel_size=self.lengths[0])
        ins, outs = list(w[:-1]) + [w[-1]], list(w[1:]) + [cfg.pose_dim]
        self.convs = nn.ModuleList(nn.Conv1d(i, o, k, padding=k // 2) for i, o in zip(ins, outs))
        self.norm = PixelNorm()
        if cfg.smooth > 0:  # fixed taps, not weights: model files without them load as they are
            taps = gaussian_kernel(cfg.smooth).float().repeat(cfg.pose_dim, 1, 1)  # (D, 1, K)
            self.register_buffer("smooth_taps", taps, persistent=False)

    DETAIL_STAGE = 4  # the stage whose output feature map a detail code offsets
    spherical = True  # latents are projected onto |z| = sqrt(N) (module docstring)

    @property
    def detail_shape(self) -> tuple[int, int]:
        """(C, T) of a detail code: the stage-4 feature map, (96, 30) with the defaults."""
        return self.cfg.widths[self.DETAIL_STAGE - 1], self.lengths[self.DETAIL_STAGE - 1]

    def forward(self, z: torch.Tensor, detail: torch.Tensor | None = None) -> torch.Tensor:
        """Clips for latents ``z`` (B, N); ``detail`` (B, C, T) or (C, T), if given, is added to
        the stage-4 feature map (then pixel-normalised again): the extra freedom of a key-pose
        search's detail refinement (:mod:`dcmm.search`), decoded by the last two stages."""
        x = project_latent(z).unsqueeze(-1)  # (B, N, 1)
        x = self.norm(F.leaky_relu(self.stage1(x), self.cfg.slope))  # (B, w0, T1)
        for s, conv in enumerate(self.convs):  # stages 2..6
            if detail is not None and s + 1 == self.DETAIL_STAGE:
                x = self.norm(x + detail)
            length = self.lengths[s + 1]
            if x.shape[-1] != length:
                x = F.interpolate(x, size=length, mode="linear", align_corners=False)  # (B, C, T_s)
            x = conv(x)
            if s < len(self.convs) - 1:
                x = self.norm(F.leaky_relu(x, self.cfg.slope))
        y = torch.tanh(x)  # (B, D, T)
        if self.cfg.smooth > 0:
            y = gaussian_lowpass(y, self.cfg.smooth, self.smooth_taps)
        return y.transpose(1, 2)  # (B, T, D)


class MinibatchStd(nn.Module):
    """Append, as one extra channel, the mean over features of the per-feature std within a group of clips.

    ``group``: clips per group (0 or at least the batch: the whole batch, one statistic for all; else the
    largest size from 2 up to it that divides the batch, or the whole batch if none does). Clip b is in the
    group of the clips b mod M, M = B / size: small groups give the discriminator a statistic per few
    clips, so that near-duplicates show."""

    def __init__(self, group: int = 0):
        super().__init__()
        self.group = group

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, T)
        B = x.shape[0]
        g = next((n for n in range(min(self.group, B), 1, -1) if B % n == 0), B)  # none: the whole batch
        std = x.float().reshape(g, B // g, *x.shape[1:]).std(dim=0, unbiased=False).mean(dim=(1, 2))  # (B / g,)
        std = std.repeat(g).to(x.dtype)  # clip b: its group's statistic
        return torch.cat([x, std[:, None, None].expand(B, 1, x.shape[2])], dim=1)  # (B, C + 1, T)


class Discriminator(nn.Module):
    """motion (B, T, D) -> one logit per clip (paper section 3.2).

    Strided Conv1d(kernel 4, stride 2) per width along time (30 -> 15 -> 7 -> 3 frames with the
    defaults), LeakyReLU, optional minibatch std, then a dense layer to one logit. Spectral
    normalisation on every layer.
    """

    def __init__(self, cfg: DiscriminatorConfig):
        super().__init__()
        self.cfg = cfg
        layers, c, t = [], cfg.pose_dim, cfg.frames
        for w in cfg.widths:
            layers.append(spectral_norm(nn.Conv1d(c, w, kernel_size=4, stride=2, padding=1)))
            c, t = w, (t + 2 - 4) // 2 + 1
        self.convs = nn.ModuleList(layers)
        self.mbstd = MinibatchStd(cfg.mbstd_group) if cfg.minibatch_std else None
        self.dense = spectral_norm(nn.Linear((c + int(cfg.minibatch_std)) * t, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.transpose(1, 2)  # (B, D, T)
        for conv in self.convs:
            x = F.leaky_relu(conv(x), self.cfg.slope)  # (B, w, T / 2)
        if self.mbstd is not None:
            x = self.mbstd(x)
        return self.dense(x.flatten(1)).squeeze(1)  # (B,)


@dataclass
class MotionManifoldConfig:
    """Holden et al. 2016 convolutional autoencoder, as published (their sizes and loss weight)."""

    frames: int = 30
    pose_dim: int = 62
    hidden: int = 256  # channels of the code
    kernel: int = 25  # temporal filter width
    dropout: float = 0.25
    l1: float = 0.01  # weight of mean |W| in the loss


class MotionManifold(nn.Module):
    """Encoder: dropout -> Conv1d(D, 256, 25, same) -> ReLU -> max-pool 2 -> code (B, 256, T/2).
    Decoder: un-pool x2 -> dropout -> Conv1d(256, D, 25, same), linear output."""

    def __init__(self, cfg: MotionManifoldConfig):
        super().__init__()
        self.cfg = cfg
        self.enc = nn.Conv1d(cfg.pose_dim, cfg.hidden, cfg.kernel, padding=cfg.kernel // 2)
        self.dec = nn.Conv1d(cfg.hidden, cfg.pose_dim, cfg.kernel, padding=cfg.kernel // 2)
        self.drop = nn.Dropout(cfg.dropout)

    @property
    def code_shape(self) -> tuple[int, int]:
        return self.cfg.hidden, self.cfg.frames // 2

    def encode(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, D) -> (B, H, T/2)
        h = F.relu(self.enc(self.drop(x.transpose(1, 2))))
        return F.max_pool1d(h, 2)

    def decode_code(self, code: torch.Tensor) -> torch.Tensor:  # (B, H, T/2) -> (B, T, D)
        # Un-pooling: each code frame is repeated twice (the published model spreads it evenly).
        h = code.repeat_interleave(2, dim=-1)  # (B, H, T)
        return self.dec(self.drop(h)).transpose(1, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode_code(self.encode(x))

    def l1_penalty(self) -> torch.Tensor:
        return self.cfg.l1 * torch.cat([p.abs().flatten() for n, p in self.named_parameters() if "weight" in n]).mean()


@dataclass
class MotionEncoderConfig:
    """The evaluation suite's feature extractor (never the model being judged)."""

    frames: int = 30
    pose_dim: int = 62
    width: int = 128
    embed: int = 64  # feature size used for the Frechet distance
    n_content: int = 10  # classes of the two heads (the dataset's content and style labels)
    n_style: int = 7
    slope: float = 0.2


class MotionEncoder(nn.Module):
    """A small motion classifier whose penultimate layer is the feature space of the Frechet
    distance, as FID uses an image classifier's and motion work an action classifier's.

      x            (B, T, D)   -> (B, D, T)
      conv 1       (B, 128, T)     Conv1d(D, 128, 5), LeakyReLU
      conv 2       (B, 128, T/2)   Conv1d(128, 128, 4, stride 2), LeakyReLU
      conv 3       (B, 128, T/4)   Conv1d(128, 128, 4, stride 2), LeakyReLU
      pool         (B, 128)        mean over time
      embed        (B, 64)         Linear, the features (``features``)
      heads        (B, 10), (B, 7) content and style logits after LeakyReLU
    """

    def __init__(self, cfg: MotionEncoderConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.convs = nn.ModuleList([nn.Conv1d(cfg.pose_dim, w, 5, padding=2),
                                    nn.Conv1d(w, w, 4, stride=2, padding=1),
                                    nn.Conv1d(w, w, 4, stride=2, padding=1)])
        self.embed = nn.Linear(w, cfg.embed)
        self.content = nn.Linear(cfg.embed, cfg.n_content)
        self.style = nn.Linear(cfg.embed, cfg.n_style)

    def features(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, D) -> (B, embed)
        h = x.transpose(1, 2)
        for conv in self.convs:
            h = F.leaky_relu(conv(h), self.cfg.slope)
        return self.embed(h.mean(dim=-1))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = F.leaky_relu(self.features(x), self.cfg.slope)
        return self.content(h), self.style(h)


@dataclass(frozen=True)
class DecoderConfig:
    """The sizes of a decoder that has no training config of its own (:class:`ManifoldDecoder`)."""

    latent_dim: int  # N: values of one flattened code
    frames: int  # T of a decoded clip
    pose_dim: int  # D of a decoded pose


class ManifoldDecoder(ConfigSizes, torch.nn.Module):
    """The autoencoder's decoder seen as a generator: code (B, H * T/2) -> clip (B, T, D)."""

    spherical = False  # codes are searched as they are (no projection onto a sphere)
    detail_shape = None  # no detail code: the code itself is the whole hidden layer

    def __init__(self, mm: MotionManifold):
        super().__init__()
        self.mm = mm.eval()
        H, L = mm.code_shape
        self.cfg = DecoderConfig(latent_dim=H * L, frames=mm.cfg.frames, pose_dim=mm.cfg.pose_dim)

    def forward(self, code: torch.Tensor, detail: torch.Tensor | None = None) -> torch.Tensor:
        if detail is not None:
            raise ValueError("the Motion Manifold decoder has no detail code")
        H, L = self.mm.code_shape
        return self.mm.decode_code(code.reshape(-1, H, L))  # (B, H * L) -> (B, H, L) -> (B, T, D)


def config_to_dict(cfg) -> dict:
    d = asdict(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def config_from_dict(cls, d: dict):
    fields = cls.__dataclass_fields__
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in fields})
