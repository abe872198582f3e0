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
from dcmm.io.files import missing_motion, read_source_text

VALID_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
MAX_JOINTS = 1024  # far above any real skeleton; a guard against absurd files
MAX_FRAMES = 10_000_000  # ~3 days at 30 fps
# Joints x frames: what converting a take costs (~160 bytes a joint-frame in mirror or prepare: 2.7 GB at
# the bound): 7 hours of a 22-joint skeleton at 30 fps, 18 times the longest take of the shared data.
# A 7 KB file declaring 200 joints and 10M frames is refused (it asked for 60 GB).
MAX_JOINT_FRAMES = 1 << 24
MAX_HIERARCHY_CHARS = 4 << 20  # 1,024 joints take ~200 KB; more is not a skeleton (and costs GBs to tokenize)
# A number as BVH writers write one; float() would also take "1_0", "infinity" and other scripts' digits.
_NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_CANONICAL_CHANNELS = {c.lower(): c for c in VALID_CHANNELS}  # Blender reads "zrotation" too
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

    def euler_order(self, j: int) -> str | None:
        """:meth:`rotation_order` completed to three axes, the file's first: the order joint j's rotations
        convert in. A hinge of one or two rotation channels ("X") is "XYZ"; the missing angles are zero."""
        order = self.rotation_order(j)
        return order and order + "".join(a for a in "XYZ" if a not in order)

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
    # Lines end at \n, \r\n or \r only: str.splitlines also ends them at \f, \v, \x1c-\x1e, \x85 and
    # \u2028/9, which would shift every later line number in a message (and split a frame in two).
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    motion_at = _find_motion_line(lines, source)
    if sum(map(len, lines[:motion_at])) > MAX_HIERARCHY_CHARS:
        raise BVHError(source, motion_at + 1, f"the hierarchy before MOTION is over {MAX_HIERARCHY_CHARS >> 20} MB "
                                              "of text: not a plausible skeleton")
    skeleton = _parse_hierarchy(lines[:motion_at], source)
    frame_time, values = _parse_motion(lines, motion_at, skeleton, source)
    return Motion(skeleton=skeleton, frame_time=frame_time, values=values, source=source)


def _find_motion_line(lines: list[str], source: str) -> int:
    for i, line in enumerate(lines):
        if line.strip().upper() == "MOTION":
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

    def is_(self, word: str) -> bool:
        """Whether the next token is the keyword ``word``, in any letter case (as Blender reads them)."""
        tok = self.peek()
        return tok is not None and tok.upper() == word.upper()

    def expect(self, word: str) -> None:
        tok = self.next(repr(word))
        if tok.upper() != word.upper():
            self.pos -= 1
            raise self.error(f"expected {word!r}, found {tok!r}")

    def number(self, what: str) -> float:
        tok = self.next(what)
        if not _NUMBER_RE.fullmatch(tok):
            self.pos -= 1
            raise self.error(f"{what}: {tok!r} is not a number")
        value = float(tok)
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
    if not toks.is_("ROOT"):
        raise toks.error(f"expected 'ROOT', found {toks.peek()!r}")
    while toks.is_("ROOT"):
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
    return _NUMBER_RE.fullmatch(tok) is not None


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
        raw = toks.next("channel name")
        c = _CANONICAL_CHANNELS.get(raw.lower(), raw)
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
            after = toks.peek()
            if after not in (None, "{") and toks.items[toks.pos][1] == toks.items[toks.pos - 1][1]:
                raise toks.error(f"joint name {name + ' ' + after!r} has a space: BVH names are one word (Blender's "
                                 f"importer reads it as {name + '_' + after!r}); write it so in the file")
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
        if tok.upper() == "JOINT":
            pending_name = True
        elif tok.upper() == "END":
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


def _header_value(lines: list[str], i: int, key: str, source: str) -> tuple[str, int]:
    """The value of the ``key`` line at or after index ``i`` (blank lines skipped) and that line's index."""
    while i < len(lines) and not lines[i].strip():
        i += 1
    if i >= len(lines):
        raise BVHError(source, i, f"missing '{key}' line (file truncated?)")
    line = lines[i].strip()
    if line[: len(key)].lower() != key.lower():
        raise BVHError(source, i + 1, f"expected '{key}', found {line[:40]!r}")
    return line[len(key) :].strip(), i


def _non_negative_int(tok: str) -> int | None:
    """``tok`` as a non-negative integer (ASCII digits only, so not "²"), else None.

    Absurdly long digit strings saturate instead of hitting Python's int-conversion limit.
    """
    if not re.fullmatch(r"[0-9]+", tok):
        return None
    return int(tok) if len(tok) <= 18 else 10**18


# numpy's loadtxt error for a bad token; its row counts from 0, its column from 1.
_CONVERT_RE = re.compile(r"could not convert string (.*) to \w+ at row (\d+), column (\d+)")


def _parse_motion(lines: list[str], motion_at: int, skeleton: Skeleton, source: str):
    num_channels = skeleton.num_channels
    frames_tok, at = _header_value(lines, motion_at + 1, "Frames:", source)
    num_frames = _non_negative_int(frames_tok)
    if num_frames is None:
        raise BVHError(source, at + 1, f"frame count {frames_tok!r} is not a non-negative integer")
    if num_frames > MAX_FRAMES:
        raise BVHError(source, at + 1, f"frame count {num_frames} is absurd (> {MAX_FRAMES})")
    if num_frames * skeleton.num_joints > MAX_JOINT_FRAMES:
        raise BVHError(source, at + 1, f"{num_frames} frames of {skeleton.num_joints} joints is more than "
                                       f"{MAX_JOINT_FRAMES:,} joint-frames: split the take")
    ft_tok, at = _header_value(lines, at + 1, "Frame Time:", source)
    if not _NUMBER_RE.fullmatch(ft_tok):
        raise BVHError(source, at + 1, f"frame time {ft_tok!r} is not a number")
    frame_time = float(ft_tok)
    if not (np.isfinite(frame_time) and MIN_FRAME_TIME <= frame_time <= MAX_FRAME_TIME):
        raise BVHError(source, at + 1, f"frame time must be positive and within {MIN_FRAME_TIME:g}-{MAX_FRAME_TIME:g} s "
                                       f"({1 / MAX_FRAME_TIME:g}-{1 / MIN_FRAME_TIME:g} fps), found {ft_tok!r}; "
                                       "fix the 'Frame Time:' line")
    # Frame lines with their 1-based line numbers; blank lines between frames are skipped, as Blender and
    # three.js skip them (a skeleton of no channels has blank frame lines: its frames are the declared count).
    rows = [(n + 1, line) for n, line in enumerate(lines[at + 1 :], start=at + 1) if line.strip()]
    if num_channels == 0:
        if rows:
            raise BVHError(source, rows[0][0], "frame values given but the skeleton has no channels")
        return frame_time, np.zeros((num_frames, 0))
    for k, (n, line) in enumerate(rows[: num_frames + 1]):  # checked here so that the message names the line
        count = len(line.split())
        if count != num_channels:
            raise BVHError(source, n, f"frame {k + 1} has {count} values but the hierarchy declares {num_channels} channels")
    if len(rows) < num_frames:  # the line named is the last one the file has
        raise BVHError(source, rows[-1][0] if rows else at + 1,
                       f"file ends after {len(rows)} of the {num_frames} frames the header declares (truncated?)")
    if len(rows) > num_frames:
        raise BVHError(source, rows[num_frames][0], f"more frame lines than the {num_frames} the header declares")
    if num_frames == 0:
        return frame_time, np.zeros((0, num_channels))
    try:
        values = np.loadtxt(io.StringIO("\n".join(line for _, line in rows)), dtype=np.float64, ndmin=2, comments=None)
    except ValueError as e:
        m = _CONVERT_RE.search(str(e))
        if m is None:
            raise BVHError(source, None, f"bad frame values: {e}") from None
        raise BVHError(source, rows[int(m.group(2))][0],
                       f"value {m.group(3)} of frame {int(m.group(2)) + 1}, {m.group(1)}, is not a number") from None
    bad = ~np.isfinite(values)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise BVHError(source, rows[int(r)][0], f"value {c + 1} is not a finite number")
    return frame_time, values


# The writer lives in dcmm.io.bvhwrite; both halves are imported from here.
from dcmm.io.bvhwrite import format_bvh, write_bvh  # noqa: E402  (bvhwrite needs this module's classes)

__all__ = ["BVHError", "Motion", "Skeleton", "format_bvh", "parse_bvh", "read_bvh", "write_bvh"]
