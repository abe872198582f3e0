"""A tiny prepared dataset built from synthetic BVH files, for model, training and editing tests."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dcmm.data import PrepareConfig, prepare
from dcmm.io.bvh import Motion, Skeleton, write_bvh

NAMES = ["Hips", "Spine", "Head", "UpperLeg_L", "LowerLeg_L", "Foot_L", "UpperLeg_R", "LowerLeg_R", "Foot_R"]
PARENTS = [-1, 0, 1, 0, 3, 4, 0, 6, 7]
OFFSETS = [[0, 90, 0], [0, 10, 0], [0, 30, 0], [10, 0, 0], [0, -40, 0], [0, -40, 0],
           [-10, 0, 0], [0, -40, 0], [0, -40, 0]]


def tiny_skeleton() -> Skeleton:
    chans = [("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")]
    chans += [("Zrotation", "Xrotation", "Yrotation")] * (len(NAMES) - 1)
    ends = [None] * len(NAMES)
    ends[2], ends[5], ends[8] = np.array([0, 10.0, 0]), np.array([0, -5.0, 10]), np.array([0, -5.0, 10])
    return Skeleton(names=list(NAMES), parents=np.array(PARENTS), offsets=np.array(OFFSETS, float),
                    channels=chans, end_sites=ends)


def walking_motion(seed: int, frames: int = 120, fps: float = 30.0) -> Motion:
    """A smooth, walk-like synthetic clip: the root moves forward, legs swing, spine sways."""
    rng = np.random.default_rng(seed)
    sk = tiny_skeleton()
    t = np.arange(frames) / fps
    speed, freq, phase = rng.uniform(50, 150), rng.uniform(0.8, 1.6), rng.uniform(0, 2 * np.pi)
    heading = rng.uniform(-np.pi, np.pi) + 0.2 * np.sin(0.5 * t)
    values = np.zeros((frames, sk.num_channels))
    values[:, 0] = np.cumsum(speed / fps * np.sin(heading))
    values[:, 1] = 90 + 2 * np.sin(2 * np.pi * 2 * freq * t + phase)
    values[:, 2] = np.cumsum(speed / fps * np.cos(heading))
    values[:, 5] = np.degrees(heading)  # Yrotation of the root
    swing = 30 * np.sin(2 * np.pi * freq * t + phase)
    col = lambda j, k: 6 + 3 * (j - 1) + k  # noqa: E731  (Z, X, Y) of non-root joint j
    values[:, col(1, 0)] = 5 * np.sin(2 * np.pi * freq * t)
    values[:, col(3, 1)], values[:, col(6, 1)] = swing, -swing
    values[:, col(4, 1)] = 20 + 20 * np.sin(2 * np.pi * freq * t + phase + 1)
    values[:, col(7, 1)] = 20 - 20 * np.sin(2 * np.pi * freq * t + phase + 1)
    values[:, col(2, 2)] = 10 * np.sin(0.7 * t + rng.uniform(0, 6))
    return Motion(skeleton=sk, frame_time=1.0 / fps, values=values)


def write_tiny_bvh_folder(folder: Path, n: int = 12, frames: int = 120) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    contents = ["walk", "run", "wave"]
    paths = []
    for i in range(n):
        p = folder / f"dataset-2_{contents[i % 3]}_normal_{i:03d}.bvh"
        write_bvh(p, walking_motion(i, frames))
        paths.append(p)
    return paths


def tiny_dataset(tmp: Path, n: int = 12, **cfg):
    write_tiny_bvh_folder(tmp / "bvh", n)
    # By file with sparse windows, as the shared data: the tests built on this set expect a test file per 10.
    return prepare([tmp / "bvh"], PrepareConfig(**({"split": "files", "dense_below": 0} | cfg)), progress=False, workers=1)
