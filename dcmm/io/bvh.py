"""BVH reader and writer (numpy).

A BVH file is a joint hierarchy (offsets, channel lists, End Sites) followed by a table of
channel values, one row per frame, columns in hierarchy order. We keep the table exactly as the
file has it (`Motion.values`, degrees and file units) so that read -> write -> read is lossless;
interpretation (rotations, positions) happens in :mod:`dcmm.kinematics` and :mod:`dcmm.features`.

The project's notation (Euler orders, radians vs degrees, quaternion order, axes) is declared once,
in :mod:`dcmm.kinematics`; this module is the boundary where angles are degrees.

Every malformed input raises :class:`BVHError` naming the file, the line and the problem.
"""
from __future__ import annotations

import io
import os
import re
import zipfile
from dataclasses import dataclass, field

import numpy as np

from dcmm.errors import DCMMError, UnknownNameError
from dcmm.io.files import atomic_write_text, missing_motion, read_source_text

VALID_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
MAX_JOINTS = 1024  # far above any real skeleton; a guard against absurd files
MAX_FRAMES = 10_000_000  # ~3 days at 30 fps
# Frame times a real take may have: 10 kHz capture to one frame per 10 s (a slow time-lapse).
# Outside them the rate is a typo or an attack (5e-324 s makes fps infinite; 1000 s per frame makes
# 30 frames last 8 hours, which a resampling export turns into millions of frames).
MIN_FRAME_TIME = 1e-4
MAX_FRAME_TIME = 10.0


class BVHError(DCMMError, ValueError):
    """A BVH file could not be read. The message names the file, the line and the problem."""

    def __init__(self, source: str, line: int | None, problem: str):
        self.source, self.line, self.problem = source, line, problem
        where = f"{source}, line {line}" if line is not None else source
        super().__init__(f"{where}: {problem}")


@dataclass
class Skeleton:
    """A joint hierarchy. Joints are in file (depth-first) order; parents come before children."""

    names: list[str]
    parents: np.ndarray  # (J,) int, -1 for a root
    offsets: np.ndarray  # (J, 3) float64, file units
    channels: list[tuple[str, ...]]  # per joint, in file order
    end_sites: list[np.ndarray | None]  # per joint: End Site offset (3,) or None

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def num_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise UnknownNameError(f"no joint named {name!r}; joints are {self.names}") from None

    def channel_offsets(self) -> np.ndarray:
        """(J + 1,) start column of each joint's channels in the frame table."""
        return np.concatenate([[0], np.cumsum([len(c) for c in self.channels])]).astype(int)

    def rotation_order(self, j: int) -> str | None:
        """Intrinsic Euler order of joint j ("ZXY"), or None if it has no rotation channels."""
        order = "".join(c[0] for c in self.channels[j] if c.endswith("rotation"))
        return order or None

    def layout_signature(self) -> tuple:
        """What two skeletons must share to be used together: names, parents, channels."""
        return (tuple(self.names), tuple(int(p) for p in self.parents), tuple(self.channels))

    def to_dict(self) -> dict:
        return {
            "names": list(self.names),
            "parents": [int(p) for p in self.parents],
            "offsets": self.offsets.tolist(),
            "channels": [list(c) for c in self.channels],
            "end_sites": [None if e is None else list(map(float, e)) for e in self.end_sites],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Skeleton":
        return cls(
            names=list(d["names"]),
            parents=np.asarray(d["parents"], dtype=int),
            offsets=np.asarray(d["offsets"], dtype=np.float64).reshape(-1, 3),
            channels=[tuple(c) for c in d["channels"]],
            end_sites=[None if e is None else np.asarray(e, dtype=np.float64) for e in d["end_sites"]],
        )


@dataclass
class Motion:
    """A skeleton plus its frame table (F, C) in file order and units (degrees)."""

    skeleton: Skeleton
    frame_time: float  # seconds per frame
    values: np.ndarray  # (F, C) float64
    source: str = field(default="<memory>")

    @property
    def num_frames(self) -> int:
        return int(self.values.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def joint_channels(self, j: int) -> np.ndarray:
        """(F, len(channels[j])) values of joint j."""
        off = self.skeleton.channel_offsets()
        return self.values[:, off[j] : off[j + 1]]


# --------------------------------------------------------------------------------------------
# Reading


def read_bvh(path: str | os.PathLike) -> Motion:
    """Read a BVH file, or a zip member written as ``archive.zip::member``."""
    name = str(path)
    try:
        text = read_source_text(name)
    except (OSError, KeyError, zipfile.BadZipFile) as e:
        raise BVHError(name, None, f"cannot read file ({getattr(e, 'strerror', None) or e})") from e
    return parse_bvh(text, name)


def parse_bvh(text: str, source: str = "<string>") -> Motion:
    """Parse BVH text. ``source`` names the file in error messages."""
    lines = text.splitlines()
    motion_at = _find_motion_line(lines, source)
    skeleton = _parse_hierarchy(lines[:motion_at], source)
    frame_time, values = _parse_motion(lines, motion_at, skeleton.num_channels, source)
    return Motion(skeleton=skeleton, frame_time=frame_time, values=values, source=source)


def _find_motion_line(lines: list[str], source: str) -> int:
    for i, line in enumerate(lines):
        if line.strip() == "MOTION":
            return i
    raise BVHError(source, *missing_motion(lines))


class _Tokens:
    """Whitespace tokens of the hierarchy, each with its 1-based line number."""

    def __init__(self, lines: list[str], source: str):
        self.source = source
        self.items = [(tok, n + 1) for n, line in enumerate(lines) for tok in line.split()]
        self.pos = 0

    def line(self) -> int:
        if self.pos < len(self.items):
            return self.items[self.pos][1]
        return self.items[-1][1] if self.items else 1

    def error(self, problem: str) -> BVHError:
        return BVHError(self.source, self.line(), problem)

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def next(self, what: str) -> str:
        if self.pos >= len(self.items):
            raise self.error(f"unexpected end of hierarchy, expected {what}")
        tok = self.items[self.pos][0]
        self.pos += 1
        return tok

    def expect(self, word: str) -> None:
        tok = self.next(repr(word))
        if tok != word:
            self.pos -= 1
            raise self.error(f"expected {word!r}, found {tok!r}")

    def number(self, what: str) -> float:
        tok = self.next(what)
        try:
            value = float(tok)
        except ValueError:
            self.pos -= 1
            raise self.error(f"{what}: {tok!r} is not a number") from None
        if not np.isfinite(value):
            self.pos -= 1
            raise self.error(f"{what}: {tok!r} is not a finite number")
        return value


def _parse_hierarchy(lines: list[str], source: str) -> Skeleton:
    toks = _Tokens(lines, source)
    toks.expect("HIERARCHY")
    sk = Skeleton(names=[], parents=np.zeros(0, int), offsets=np.zeros((0, 3)), channels=[], end_sites=[])
    parents: list[int] = []
    offsets: list[list[float]] = []
    if toks.peek() != "ROOT":
        raise toks.error(f"expected 'ROOT', found {toks.peek()!r}")
    while toks.peek() == "ROOT":
        toks.next("ROOT")
        root = len(sk.names)
        _parse_joint(toks, sk, parents, offsets, parent=-1)
        closed_at = toks.items[toks.pos - 1][1]  # line of the '}' that closed this root
    if toks.peek() is not None:
        raise toks.error(f"unexpected {toks.peek()!r} after the hierarchy: the '}}' on line {closed_at} "
                         f"closed the root {sk.names[root]!r} (unbalanced braces?)")
    sk.parents = np.asarray(parents, dtype=int)
    sk.offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
    return sk


def _is_number(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def _parse_offset(toks: _Tokens) -> list[float]:
    toks.expect("OFFSET")
    at = toks.items[toks.pos - 1][1]
    values = []
    for k in range(3):
        tok = toks.peek()
        if tok is not None and toks.line() != at and not _is_number(tok):  # the line had too few
            raise BVHError(toks.source, at, f"OFFSET has {k} values, expected 3 (then {tok!r})")
        values.append(toks.number("OFFSET value"))
    return values


def _parse_channels(toks: _Tokens, joint: str) -> tuple[str, ...]:
    toks.expect("CHANNELS")
    at = toks.items[toks.pos - 1][1]
    count_tok = toks.next("channel count")
    count = _non_negative_int(count_tok)
    if count is None or count > 6:
        toks.pos -= 1
        raise toks.error(f"channel count must be 0-6, found {count_tok!r}")
    chans: list[str] = []
    for k in range(count):
        c = toks.next("channel name")
        if c not in VALID_CHANNELS:
            toks.pos -= 1
            if toks.line() != at:  # the list ended early and the next keyword followed
                raise BVHError(toks.source, at, f"CHANNELS declares {count} channels for joint {joint!r} "
                                                f"but lists {k} (then {c!r})")
            raise toks.error(f"unknown channel {c!r} for joint {joint!r}")
        if c in chans:
            toks.pos -= 1
            raise toks.error(f"repeated channel {c!r} in joint {joint!r}")
        chans.append(c)
    return tuple(chans)


def _parse_joint(toks: _Tokens, sk: Skeleton, parents: list, offsets: list, parent: int) -> None:
    """Parse one ``NAME { OFFSET .. CHANNELS .. children }`` block (iteratively over depth)."""
    # An explicit stack keeps deep (malicious) nesting from hitting Python's recursion limit.
    stack = [parent]
    pending_name = True
    while stack:
        if pending_name:
            name = toks.next("joint name")
            toks.pos -= 1  # errors about the name point at its line
            if name in ("{", "}"):
                raise toks.error("missing joint name")
            if name in sk.names:
                raise toks.error(f"duplicate joint name {name!r}")
            if len(sk.names) >= MAX_JOINTS:
                raise toks.error(f"more than {MAX_JOINTS} joints: not a plausible skeleton")
            toks.pos += 1
            toks.expect("{")
            offset = _parse_offset(toks)
            chans = _parse_channels(toks, name)
            sk.names.append(name)
            parents.append(stack[-1])
            offsets.append(offset)
            sk.channels.append(chans)
            sk.end_sites.append(None)
            stack.append(len(sk.names) - 1)
            pending_name = False
        if toks.peek() is None:
            raise toks.error(f"hierarchy ends inside joint {sk.names[stack[-1]]!r}: missing '}}' "
                             "(unbalanced braces or truncated file)")
        tok = toks.next("'JOINT', 'End Site' or '}'")
        if tok == "JOINT":
            pending_name = True
        elif tok == "End":
            if sk.end_sites[stack[-1]] is not None:
                toks.pos -= 1
                raise toks.error(f"second End Site in joint {sk.names[stack[-1]]!r}")
            toks.expect("Site")
            toks.expect("{")
            sk.end_sites[stack[-1]] = np.asarray(_parse_offset(toks))
            toks.expect("}")
        elif tok == "}":
            stack.pop()
            if len(stack) == 1:  # closed the block of the joint this call started
                return
        else:
            toks.pos -= 1
            raise toks.error(f"expected 'JOINT', 'End Site' or '}}', found {tok!r}")
    raise toks.error("unbalanced braces")  # pragma: no cover - loop exits via return


def _header_value(lines: list[str], i: int, key: str, source: str) -> str:
    if i >= len(lines):
        raise BVHError(source, i + 1, f"missing '{key}' line (file truncated?)")
    line = lines[i].strip()
    if not line.startswith(key):
        raise BVHError(source, i + 1, f"expected '{key}', found {line[:40]!r}")
    return line[len(key) :].strip()


def _non_negative_int(tok: str) -> int | None:
    """``tok`` as a non-negative integer (ASCII digits only, so not "²"), else None.

    Absurdly long digit strings saturate instead of hitting Python's int-conversion limit.
    """
    if not re.fullmatch(r"[0-9]+", tok):
        return None
    return int(tok) if len(tok) <= 18 else 10**18


# numpy's loadtxt error for a bad token; its row counts from 0, its column from 1.
_CONVERT_RE = re.compile(r"could not convert string (.*) to \w+ at row (\d+), column (\d+)")


def _parse_motion(lines: list[str], motion_at: int, num_channels: int, source: str):
    i = motion_at + 1
    frames_tok = _header_value(lines, i, "Frames:", source)
    num_frames = _non_negative_int(frames_tok)
    if num_frames is None:
        raise BVHError(source, i + 1, f"frame count {frames_tok!r} is not a non-negative integer")
    if num_frames > MAX_FRAMES:
        raise BVHError(source, i + 1, f"frame count {num_frames} is absurd (> {MAX_FRAMES})")
    ft_tok = _header_value(lines, i + 1, "Frame Time:", source)
    try:
        frame_time = float(ft_tok)
    except ValueError:
        raise BVHError(source, i + 2, f"frame time {ft_tok!r} is not a number") from None
    if not (np.isfinite(frame_time) and MIN_FRAME_TIME <= frame_time <= MAX_FRAME_TIME):
        raise BVHError(source, i + 2, f"frame time must be positive and within {MIN_FRAME_TIME:g}-{MAX_FRAME_TIME:g} s "
                                      f"({1 / MAX_FRAME_TIME:g}-{1 / MIN_FRAME_TIME:g} fps), found {ft_tok!r}; "
                                      "fix the 'Frame Time:' line")
    first = i + 2  # index of the first frame line
    body = lines[first:]
    while body and not body[-1].strip():  # trailing blank lines are harmless
        body.pop()
    if num_channels == 0:  # frame lines are blank, so the loop above may have removed them all
        for k, line in enumerate(body):
            if line.strip():
                raise BVHError(source, first + k + 1, "frame values given but the skeleton has no channels")
        return frame_time, np.zeros((num_frames, 0))
    for k, line in enumerate(body):  # checked here so that the message names the right line
        n = len(line.split())
        if n != num_channels:
            raise BVHError(source, first + k + 1,
                           f"frame {k + 1} has {n} values but the hierarchy declares {num_channels} channels")
    if len(body) < num_frames:  # the line named is the last one the file has
        raise BVHError(source, first + len(body),
                       f"file ends after {len(body)} of the {num_frames} frames the header declares (truncated?)")
    if len(body) > num_frames:
        raise BVHError(source, first + num_frames + 1,
                       f"more frame lines than the {num_frames} the header declares")
    if num_frames == 0:
        return frame_time, np.zeros((0, num_channels))
    try:
        values = np.loadtxt(io.StringIO("\n".join(body)), dtype=np.float64, ndmin=2, comments=None)
    except ValueError as e:
        m = _CONVERT_RE.search(str(e))
        if m is None:
            raise BVHError(source, None, f"bad frame values: {e}") from None
        raise BVHError(source, first + int(m.group(2)) + 1,
                       f"value {m.group(3)} of frame {int(m.group(2)) + 1}, {m.group(1)}, is not a number") from None
    bad = ~np.isfinite(values)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise BVHError(source, first + int(r) + 1, f"value {c + 1} is not a finite number")
    return frame_time, values


# --------------------------------------------------------------------------------------------
# Writing


def _fmt(v: float) -> str:
    return np.format_float_positional(float(v), trim="-", precision=9)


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
    out.append(f"Frame Time: {motion.frame_time:.9g}")
    buf = io.StringIO()
    if motion.num_frames and motion.values.shape[1]:
        # %.10g keeps 1e-6 absolute precision for values below 10^4 (degrees, cm): lossless here.
        np.savetxt(buf, motion.values, fmt="%.10g", delimiter=" ")
    elif motion.num_frames:
        buf.write("\n" * motion.num_frames)
    return "\n".join(out) + "\n" + buf.getvalue()


def write_bvh(path: str | os.PathLike, motion: Motion) -> None:
    """Write ``motion`` to ``path`` atomically (temporary file, then rename)."""
    atomic_write_text(path, format_bvh(motion))
