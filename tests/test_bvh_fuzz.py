"""Fuzzing the BVH reader: mutated real and synthetic files give a Motion or a BVHError, fast.

Whatever ``parse_bvh`` returns must also be a sound Motion (shapes agree, values finite) that the
writer can write and the reader read back unchanged.
"""
from __future__ import annotations

import re
import zipfile

import numpy as np
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from tests.conftest import find_real_zip, real_members
from dcmm.io.bvh import MAX_FRAME_TIME, MIN_FRAME_TIME, BVHError, Motion, format_bvh, parse_bvh
from tests.synthetic import assert_same_motion, make_bvh_text



def _truncate_frames(text: str, keep: int) -> str:
    """A real file cut down to its first ``keep`` frames (header adjusted): still valid."""
    lines = text.splitlines()
    m = next(i for i, ln in enumerate(lines) if ln.strip() == "MOTION")
    return "\n".join(lines[: m + 1] + [f"Frames: {keep}"] + lines[m + 2 : m + 3 + keep]) + "\n"


def _real_bases() -> list[str]:
    path = find_real_zip()
    if path is None:
        return []
    with zipfile.ZipFile(path) as zf:
        return [_truncate_frames(zf.read(m).decode("utf-8"), 3) for m in real_members(path)[:2]]


SYNTHETIC_BASES = [
    make_bvh_text(3, frames=3, seed=0),
    make_bvh_text(4, frames=2, channels=6, orders="XYZ", seed=1, end_sites=[0, 2, 3]),
    make_bvh_text(5, frames=3, channels=[6, 3, 6, 3, 3], orders=["ZYX", "ZXY", "XYZ", "YZX", "ZYX"],
                  seed=2, site_first=True, end_sites=[1, 3, 4]),
    make_bvh_text(4, frames=2, parents=[-1, 0, -1, 2], root_channels=3, seed=3, indent="  "),
    make_bvh_text(2, frames=0, seed=4),
]
REAL_BASES = _real_bases()
BASES = SYNTHETIC_BASES + REAL_BASES

TOKENS = ["{", "}", "JOINT", "ROOT", "End Site", "End", "Site", "OFFSET", "CHANNELS", "MOTION",
          "HIERARCHY", "Frames:", "Frame Time:", "nan", "-nan", "inf", "-inf", "1e400", "1e-400", "0",
          "-1", "3", "6", "7", "1.5", "1_0", "0x1F", "Xrotation", "Zposition", "Wrotation", "\n", "\t",
          " ", "\r", "\r\n", "\x0b", "\x0c", "\x1c", "\x85", "\u2028", "\xa0", "\x00", "\u00b2", "\u0661",
          "\ufeff", "#", "'", '"', "9" * 5000]
HUGE = ["1e308", "-1e308", "1e999", "10000000000", str(10**9), "9" * 30, "9" * 5000, "nan", "inf",
        "-0", "0", "-5", "7", "2.5", "0.0", "1e-320", "\u00b2", "\u0661", "\u0663", "\uff16", "+3", ""]
NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def _pos(draw, text: str) -> int:
    return draw(st.integers(0, len(text)))


def _delete_span(draw, text):
    i = _pos(draw, text)
    return text[:i] + text[i + draw(st.integers(0, 60)):]


def _insert(draw, text):
    i = _pos(draw, text)
    piece = draw(st.one_of(st.sampled_from(TOKENS), st.text(max_size=12),
                           st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=12)))
    sep = draw(st.sampled_from(["", " ", "\n"]))
    return text[:i] + sep + piece + sep + text[i:]


def _truncate(draw, text):
    return text[:_pos(draw, text)]


def _line_op(draw, text):
    lines = text.split("\n")
    i = draw(st.integers(0, len(lines) - 1))
    op = draw(st.sampled_from(["dup", "drop", "swap", "blank"]))
    if op == "dup":
        lines.insert(i, lines[i])
    elif op == "drop":
        del lines[i]
    elif op == "swap":
        j = draw(st.integers(0, len(lines) - 1))
        lines[i], lines[j] = lines[j], lines[i]
    else:
        lines[i] = ""
    return "\n".join(lines)


def _number_op(draw, text):
    spans = [m.span() for m in NUMBER.finditer(text)]
    if not spans:
        return text
    a, b = spans[draw(st.integers(0, len(spans) - 1))]
    return text[:a] + draw(st.sampled_from(HUGE)) + text[b:]


def _token_swap(draw, text):
    """Replace one whitespace token by another keyword or value."""
    spans = [m.span() for m in re.finditer(r"\S+", text)]
    if not spans:
        return text
    a, b = spans[draw(st.integers(0, len(spans) - 1))]
    return text[:a] + draw(st.sampled_from(TOKENS)) + text[b:]


KEYWORD_VALUE = re.compile(r"(?:CHANNELS|Frames:|Frame Time:|OFFSET)[ \t]+(\S+)")


def _keyword_value_op(draw, text):
    """Replace the value after CHANNELS / Frames: / Frame Time: / OFFSET (few, but they matter)."""
    spans = [m.span(1) for m in KEYWORD_VALUE.finditer(text)]
    if not spans:
        return text
    a, b = spans[draw(st.integers(0, len(spans) - 1))]
    return text[:a] + draw(st.sampled_from(HUGE)) + text[b:]


MUTATIONS = [_delete_span, _insert, _truncate, _line_op, _number_op, _token_swap, _keyword_value_op]


@st.composite
def mutated_bvh(draw):
    text = draw(st.sampled_from(BASES))
    for _ in range(draw(st.integers(1, 4))):
        text = draw(st.sampled_from(MUTATIONS))(draw, text)
    return text


def check_parse(text: str) -> str:
    """The contract: a sound Motion (that round-trips) or a BVHError naming the source."""
    try:
        m = parse_bvh(text, "fuzz.bvh")  # a hang is caught by the suite's per-test timeout
    except BVHError as e:
        assert str(e).startswith("fuzz.bvh"), str(e)
        assert e.line is None or 1 <= e.line <= max(1, len(text.splitlines()) + 1), (e.line, str(e))
        assert e.problem
        m = None
    if m is None:
        return "BVHError"
    assert isinstance(m, Motion)
    sk = m.skeleton
    assert m.values.shape == (m.num_frames, sk.num_channels)
    assert np.all(np.isfinite(m.values)) and np.all(np.isfinite(sk.offsets))
    assert MIN_FRAME_TIME <= m.frame_time <= MAX_FRAME_TIME
    assert len(sk.names) == len(set(sk.names)) == len(sk.parents) == len(sk.channels) == len(sk.end_sites)
    assert all(p < j for j, p in enumerate(sk.parents))
    assert_same_motion(m, parse_bvh(format_bvh(m), "again.bvh"))
    return "Motion"


def test_bases_are_valid():
    assert len(BASES) >= len(SYNTHETIC_BASES)
    for text in BASES:
        assert check_parse(text) == "Motion"


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_bvh())
# Cases that once escaped as a plain ValueError or mis-named their line (kept as regressions):
@example(SYNTHETIC_BASES[0].replace("CHANNELS 6", "CHANNELS \u00b2", 1))
@example(SYNTHETIC_BASES[0].replace("Frames:\t3", "Frames:\t\u00b2"))
@example(SYNTHETIC_BASES[0].replace("CHANNELS 6", "CHANNELS " + "9" * 5000, 1))
@example(SYNTHETIC_BASES[0].replace("Frames:\t3", "Frames:\t" + "9" * 5000))
@example(SYNTHETIC_BASES[1].replace("MOTION", "}\nMOTION"))
def test_fuzzed_bvh_gives_motion_or_bvh_error(text):
    event(check_parse(text))  # outcome shares show with --hypothesis-show-statistics


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(max_size=300))
def test_arbitrary_text_gives_motion_or_bvh_error(text):
    check_parse(text)
    check_parse("HIERARCHY\n" + text)
