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

def format_bvh(motion: Motion) -> str:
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


def write_bvh(path: str | os.PathLike, motion: Motion) -> None:
    """Write ``motion`` to ``path`` atomically (temporary file, then rename)."""
    atomic_write_text(path, format_bvh(motion))
