"""Settings of ``dcmm evaluate``: how many clips, queries and windows each section uses, and when a
planted foot counts as skating."""
from __future__ import annotations

from dataclasses import dataclass, field

from dcmm.cleanup import CleanupConfig


@dataclass
class FootConfig:
    """When a planted foot counts as skating (:func:`dcmm.evaluate.foot_sliding_fraction`)."""

    slide_speed: float = 15.0  # cm/s: a planted foot moving faster than this is skating
    contact: CleanupConfig = field(default_factory=CleanupConfig)  # how contacts are detected


@dataclass
class EvalConfig:
    """Sizes and seeds of every section of ``dcmm evaluate`` (the CLI's ``--quick`` shrinks them)."""

    n: int = 1000  # clips per set
    seed: int = 0  # every section derives its own seeds from this one
    train_subsample: int = 10  # every k-th training window is the reference (dense windows overlap)
    world_clips: int = 200  # clips per set for foot sliding and world-space speed/jerk
    birthday_sizes: tuple[int, ...] = (25, 50, 100, 200, 400, 800)  # batch sizes s of the birthday test
    birthday_trials: int = 20  # batches drawn per size
    keypose_queries: int = 10  # per number of keys (1 and 3)
    keypose_max_iter: int = 300  # CMA-ES iteration cap of the search figures
    inbetween_windows: int = 100  # test windows per gap (the LAFAN1 figures need 100: ~1.2 s per window and gap)
    gaps: tuple[int, ...] = (5, 10, 15, 29)  # frames between in-betweening keys
    transitions: int = 50  # latent pairs for the transition figures
