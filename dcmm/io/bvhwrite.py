"""BVH writer: the inverse of :func:`dcmm.io.bvh.parse_bvh`.

Offsets and the frame time are written with the fewest digits that read back as the same float (exact);
frame values with 10 significant digits, 1e-6 absolute below 10^4 (degrees, cm): every value of a
captured take (which files hold to 6-7 digits) reads back as written.
"""
from __future__ import annotations

import io
import os
from typing import TYPE_CHECKING

import numpy as np

from dcmm.io.files import atomic_write_text

if TYPE_CHECKING:
    from dcmm.io.bvh import Motion


def _fmt(v: float) -> str:
    """The shortest positional decimal that reads back as ``v`` exactly (1.87007e-05 -> 0.0000187007)."""
    return np.format_float_positional(float(v), trim="-")


def root_positions_only(motion: Motion) -> Motion:
    """The same motion with position channels only on the joints whose translation moves (the root), their
    OFFSET zero, and every other joint's constant translation in its OFFSET: the layout three.js's BVHLoader
    reads right, which adds OFFSET to position channels (a file of the shared data's layout, position
    channels equal to the offsets on every joint, plays there with every bone twice as long). DCMM, Blender
    and this layout agree on every joint's translation: position channels where there are any, else OFFSET."""
    from dcmm.io.bvh import Motion, Skeleton

    sk, values = motion.skeleton, motion.values
    start = sk.channel_offsets()
    offsets, channels, columns = sk.offsets.copy(), [], []
    for j, chans in enumerate(sk.channels):
        cols = {c: start[j] + k for k, c in enumerate(chans)}
        pos = [cols[f"{a}position"] for a in "XYZ" if f"{a}position" in cols]
        keep = list(chans)
        if len(pos) == 3 and (len(values) == 0 or np.all(values[:, pos] == values[:1, pos])):
            if len(values):  # a constant translation: the OFFSET it is (exact: the reader takes the channels)
                offsets[j] = values[0, pos]
            keep = [c for c in chans if not c.endswith("position")]
        elif len(pos) == 3:  # a moving translation: the channels alone, so that three.js adds nothing
            offsets[j] = 0.0
        channels.append(tuple(keep))
        columns += [cols[c] for c in keep]
    skeleton = Skeleton(names=list(sk.names), parents=sk.parents.copy(), offsets=offsets, channels=channels,
                        end_sites=list(sk.end_sites))
    return Motion(skeleton, motion.frame_time, values[:, columns], motion.source)


def format_bvh(motion: Motion, rotations_only: bool = False) -> str:
    """BVH text of ``motion``; ``rotations_only``: in the layout of :func:`root_positions_only`."""
    if rotations_only:
        motion = root_positions_only(motion)
    sk = motion.skeleton
    shape = np.shape(motion.values)
    if len(shape) != 2 or shape[1] != sk.num_channels:
        raise ValueError(f"{motion.source}: values have shape {shape}, expected (frames, {sk.num_channels})")
    if not np.all(np.isfinite(motion.values)):
        raise ValueError(f"{motion.source}: values contain NaN or infinity; a BVH file cannot hold them")
    if not (np.isfinite(motion.frame_time) and motion.frame_time > 0):
        raise ValueError(f"{motion.source}: frame time must be positive, not {motion.frame_time}")
    out = ["HIERARCHY"]
    children: list[list[int]] = [[] for _ in sk.names]
    for j, p in enumerate(sk.parents):
        if p >= 0:
            children[p].append(j)

    # Depth-first with an explicit stack, so that any hierarchy the reader accepts (however deep)
    # can be written back. An entry (j, depth, False) opens joint j, (j, depth, True) closes it.
    stack = [(j, 0, False) for j in reversed(range(sk.num_joints)) if sk.parents[j] < 0]
    while stack:
        j, depth, closing = stack.pop()
        pad = "\t" * depth
        if closing:
            if sk.end_sites[j] is not None:
                out.append(f"{pad}\tEnd Site")
                out.append(f"{pad}\t{{")
                out.append(f"{pad}\t\tOFFSET " + " ".join(_fmt(v) for v in sk.end_sites[j]))
                out.append(f"{pad}\t}}")
            out.append(f"{pad}}}")
            continue
        kind = "ROOT" if sk.parents[j] < 0 else "JOINT"
        out.append(f"{pad}{kind} {sk.names[j]}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET " + " ".join(_fmt(v) for v in sk.offsets[j]))
        out.append(f"{pad}\tCHANNELS {len(sk.channels[j])}" + "".join(f" {c}" for c in sk.channels[j]))
        stack.append((j, depth, True))
        stack.extend((c, depth + 1, False) for c in reversed(children[j]))
    out.append("MOTION")
    out.append(f"Frames: {motion.num_frames}")
    out.append(f"Frame Time: {_fmt(motion.frame_time)}")
    buf = io.StringIO()
    if motion.num_frames and motion.values.shape[1]:
        np.savetxt(buf, motion.values, fmt="%.10g", delimiter=" ")
    elif motion.num_frames:
        buf.write("\n" * motion.num_frames)
    return "\n".join(out) + "\n" + buf.getvalue()


def write_bvh(path: str | os.PathLike, motion: Motion, rotations_only: bool = False) -> None:
    """Write ``motion`` to ``path`` atomically (temporary file, then rename)."""
    atomic_write_text(path, format_bvh(motion, rotations_only))
