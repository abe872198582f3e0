"""BVH reader/writer: lossless round trips, zip members, precise errors, atomic writes."""
from __future__ import annotations

import json
import os
import re
import zipfile

import numpy as np
import pytest

from dcmm.io import bvh as bvh_mod
from dcmm.io.bvh import BVHError, Motion, format_bvh, parse_bvh, read_bvh, write_bvh
from dcmm.io.files import atomic_path
from tests.synthetic import assert_same_motion, make_bvh_text, make_skeleton, make_values

# ------------------------------------------------------------------ round trips (synthetic)

MIXED_CHANNELS = [6, 3, 6, 3, 3, 6, 3, 3, 3, 6]
MIXED_ORDERS = ["ZYX", "XYZ", "ZXY", "ZYX", "XYZ", "ZXY", "YXZ", "YZX", "XZY", "ZYX"]

SYNTHETIC_CASES = {
    "3ch-zxy": dict(num_joints=6, channels=3, orders="ZXY"),
    "6ch-xyz": dict(num_joints=8, channels=6, orders="XYZ", seed=2),
    "3ch-zyx-rot-root": dict(num_joints=5, channels=3, root_channels=3, orders="ZYX", seed=3),
    "mixed-orders-channels": dict(num_joints=10, channels=MIXED_CHANNELS, orders=MIXED_ORDERS, seed=4),
    "inner-end-sites-first": dict(num_joints=10, channels=MIXED_CHANNELS, orders=MIXED_ORDERS,
                                  end_sites=[0, 2, 3, 6, 9], site_first=True, seed=5),
    "static-root": dict(num_joints=7, static_root=True, channels=6, orders="ZXY", seed=6),
    "two-roots": dict(num_joints=6, parents=[-1, 0, 1, -1, 3, 3], orders="ZYX", seed=7),
    "spaces-indent": dict(num_joints=4, indent="  ", orders="XYZ", seed=8),
    "one-frame": dict(num_joints=3, frames=1, seed=9),
    "zero-frames": dict(num_joints=3, frames=0, seed=10),
    "no-end-sites": dict(num_joints=4, end_sites=[], seed=11),
}


@pytest.mark.parametrize("case", sorted(SYNTHETIC_CASES))
def test_synthetic_read_write_read_identity(case, tmp_path):
    kwargs = SYNTHETIC_CASES[case]
    text = make_bvh_text(**kwargs)
    src = tmp_path / "a.bvh"
    src.write_text(text)
    first = read_bvh(src)
    assert first.source == str(src)
    write_bvh(tmp_path / "b.bvh", first)
    second = read_bvh(tmp_path / "b.bvh")
    assert_same_motion(first, second)


@pytest.mark.parametrize("case", sorted(SYNTHETIC_CASES))
def test_synthetic_reader_returns_what_was_built(case):
    """The reader is right, not just self-consistent with the writer."""
    kw = dict(SYNTHETIC_CASES[case])
    skel_kw = {k: kw.pop(k) for k in ("channels", "root_channels", "orders", "parents", "end_sites",
                                      "static_root") if k in kw}
    seed = kw.pop("seed", 0)
    frames = kw.pop("frames", 20)
    skel = make_skeleton(kw.pop("num_joints"), seed=seed, **skel_kw)
    values = make_values(skel, frames, seed=seed)
    m = parse_bvh(make_bvh_text(**SYNTHETIC_CASES[case]))
    sk = m.skeleton
    assert sk.names == skel["names"]
    assert list(sk.parents) == skel["parents"]
    assert sk.channels == skel["channels"]
    np.testing.assert_allclose(sk.offsets, skel["offsets"], atol=1e-6)
    for got, want in zip(sk.end_sites, skel["end_sites"]):
        assert (got is None) == (want is None)
        if want is not None:
            np.testing.assert_allclose(got, want, atol=1e-6)
    assert values.shape == m.values.shape == (frames, sk.num_channels)
    np.testing.assert_allclose(m.values, values, atol=1e-6)
    assert m.frame_time == pytest.approx(0.0333333)
    for j in range(sk.num_joints):
        assert sk.rotation_order(j) == "".join(c[0] for c in skel["channels"][j] if c.endswith("rotation"))


def test_full_precision_values_round_trip():
    """Arbitrary float64 values (not just the 6 decimals files usually carry) survive to 1e-6."""
    m = parse_bvh(make_bvh_text(5, frames=30, channels=6, seed=12))
    rng = np.random.default_rng(0)
    m.values = rng.uniform(-9999.0, 9999.0, m.values.shape)
    m.skeleton.offsets = rng.uniform(-500, 500, m.skeleton.offsets.shape)
    m.frame_time = 1 / 24
    back = parse_bvh(format_bvh(m))
    assert_same_motion(m, back)
    assert back.frame_time == pytest.approx(1 / 24, rel=1e-9)


def test_very_deep_hierarchy_round_trips():
    """Nothing the reader accepts breaks the writer (no recursion limit in either)."""
    n = bvh_mod.MAX_JOINTS
    m = parse_bvh(make_bvh_text(n, parents=[-1] + list(range(n - 1)), frames=2))
    assert m.skeleton.num_joints == n
    assert_same_motion(m, parse_bvh(format_bvh(m)))
    too_many = make_bvh_text(n + 1, parents=[-1] + list(range(n)), frames=1)
    with pytest.raises(BVHError, match="more than 1024 joints"):
        parse_bvh(too_many)


def test_zero_channel_skeleton_round_trips():
    text = ("HIERARCHY\nROOT A\n{\n OFFSET 0 0 0\n CHANNELS 0\n JOINT B\n {\n  OFFSET 0 1 0\n  CHANNELS 0\n"
            "  End Site\n  {\n   OFFSET 0 1 0\n  }\n }\n}\nMOTION\nFrames: 3\nFrame Time: 0.1\n\n\n\n")
    m = parse_bvh(text)
    assert m.values.shape == (3, 0)
    assert_same_motion(m, parse_bvh(format_bvh(m)))


# ------------------------------------------------------------------ skeleton helpers

def test_skeleton_dict_round_trip_keeps_every_field():
    m = parse_bvh(make_bvh_text(**SYNTHETIC_CASES["inner-end-sites-first"]))
    sk = m.skeleton
    d = sk.to_dict()
    assert d["names"] == sk.names and d["parents"] == sk.parents.tolist()
    assert d["channels"] == [list(c) for c in sk.channels]
    assert [e is None for e in d["end_sites"]] == [e is None for e in sk.end_sites]
    back = type(sk).from_dict(json.loads(json.dumps(d)))  # through JSON, as model files store it
    assert back.names == sk.names and back.channels == sk.channels
    assert back.parents.dtype.kind == "i"
    np.testing.assert_array_equal(back.parents, sk.parents)
    assert back.offsets.dtype == np.float64 and back.offsets.shape == (sk.num_joints, 3)
    np.testing.assert_array_equal(back.offsets, sk.offsets)
    for e, f in zip(back.end_sites, sk.end_sites):
        assert (e is None) == (f is None)
        if e is not None:
            assert e.dtype == np.float64
            np.testing.assert_array_equal(e, f)
    assert back.layout_signature() == sk.layout_signature()


def test_skeleton_from_dict_gives_float_offsets_and_int_parents_for_any_json_numbers():
    d = {"names": ["A", "B"], "parents": [-1, 0], "offsets": [[0, 1, 2], [3, 4, 5]],
         "channels": [["Zrotation"], []], "end_sites": [None, [0, 1, 0]]}
    sk = bvh_mod.Skeleton.from_dict(d)
    assert sk.offsets.dtype == np.float64 and sk.end_sites[1].dtype == np.float64
    assert sk.parents.dtype.kind == "i" and sk.channels == [("Zrotation",), ()]
    empty = bvh_mod.Skeleton.from_dict({"names": [], "parents": [], "offsets": [], "channels": [], "end_sites": []})
    assert empty.parents.dtype.kind == "i" and empty.offsets.shape == (0, 3)


def test_skeleton_layout_signature_index_and_channel_columns():
    m = parse_bvh(make_bvh_text(4, frames=3, channels=[6, 3, 6, 3], seed=1))
    sk = m.skeleton
    np.testing.assert_array_equal(sk.channel_offsets(), [0, 6, 9, 15, 18])
    assert sk.layout_signature() == (tuple(sk.names), tuple(sk.parents.tolist()), tuple(sk.channels))
    other = parse_bvh(make_bvh_text(4, frames=3, channels=[6, 3, 3, 3], seed=1)).skeleton
    assert other.layout_signature() != sk.layout_signature()
    assert sk.index(sk.names[2]) == 2
    with pytest.raises(KeyError, match="no joint named 'nope'"):
        sk.index("nope")
    np.testing.assert_array_equal(m.joint_channels(2), m.values[:, 9:15])
    np.testing.assert_array_equal(m.joint_channels(0), m.values[:, 0:6])


def _two_joint_motion(values, frame_time=1 / 30) -> Motion:
    sk = bvh_mod.Skeleton(names=["Hips", "Chest"], parents=np.array([-1, 0]),
                          offsets=np.array([[0.0, 0.0, 0.0], [1.23456789012, 10.0, -0.5]]),
                          channels=[("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"),
                                    ("Zrotation", "Xrotation", "Yrotation")],
                          end_sites=[None, np.array([0.0, 2.5, 0.0])])
    return Motion(sk, frame_time, np.asarray(values, dtype=np.float64))


def test_writer_text_is_exactly_the_usual_layout():
    """Tabs per depth, offsets and frame time with the fewest digits that read back exactly, values as %.10g."""
    m = _two_joint_motion([[1, 2, 3, 4, 5, 6, 7, 8, 9.5], [0.1234567891, -2, 0, 0, 0, 0, 0, 0, 1e-7]])
    want = ("HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 0\n"
            "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
            "\tJOINT Chest\n\t{\n\t\tOFFSET 1.23456789012 10 -0.5\n\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n"
            "\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0 2.5 0\n\t\t}\n\t}\n}\n"
            "MOTION\nFrames: 2\nFrame Time: 0.03333333333333333\n"
            "1 2 3 4 5 6 7 8 9.5\n0.1234567891 -2 0 0 0 0 0 0 1e-07\n")
    assert format_bvh(m) == want


def test_writer_zero_channels_writes_one_blank_line_per_frame():
    sk = bvh_mod.Skeleton(names=["A"], parents=np.array([-1]), offsets=np.zeros((1, 3)), channels=[()],
                          end_sites=[None])
    text = format_bvh(Motion(sk, 0.1, np.zeros((3, 0))))
    assert text.endswith("Frames: 3\nFrame Time: 0.1\n\n\n\n")
    assert format_bvh(Motion(sk, 0.1, np.zeros((0, 0)))).endswith("Frames: 0\nFrame Time: 0.1\n")


@pytest.mark.parametrize("ft", [0.0, -0.1, float("inf"), float("nan")])
def test_writer_refuses_a_frame_time_that_is_not_positive(ft):
    with pytest.raises(ValueError, match="frame time must be positive"):
        format_bvh(_two_joint_motion(np.zeros((1, 9)), frame_time=ft))


# ------------------------------------------------------------------ round trips (real data)

def _naive_values(text: str) -> np.ndarray:
    """Frame table parsed independently of the library: the lines after 'Frame Time:'."""
    lines = text.splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("Frame Time:"))
    return np.array([[float(v) for v in ln.split()] for ln in lines[k + 1:] if ln.strip()])


def test_real_clips_read_write_read_identity(real_texts, tmp_path):
    clips = real_texts(20)
    assert len(clips) == 20
    for name, text in clips:
        m = parse_bvh(text, name)
        sk = m.skeleton
        assert sk.num_joints == 22 and sk.names[:2] == ["joint_Root", "Hips"]
        assert all(c == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
                   for c in sk.channels)
        assert m.fps == pytest.approx(30.0, rel=1e-4)
        assert sum(e is not None for e in sk.end_sites) == 5  # head, hands, toes
        declared = int(re.search(r"Frames:\s*(\d+)", text).group(1))
        assert m.num_frames == declared
        np.testing.assert_array_equal(m.values, _naive_values(text))
        out = tmp_path / "out.bvh"
        write_bvh(out, m)
        back = read_bvh(out)
        assert_same_motion(m, back)


# ------------------------------------------------------------------ zip members

def test_read_zip_member(tmp_path):
    text = make_bvh_text(4, frames=6, seed=13)
    archive = tmp_path / "archive.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("clips/walk_001.bvh", text)
        zf.writestr("readme.txt", "not a bvh")
    name = f"{archive}::clips/walk_001.bvh"
    m = read_bvh(name)
    assert m.source == name
    assert_same_motion(m, parse_bvh(text))


def test_read_errors_are_bvh_errors(tmp_path):
    archive = tmp_path / "archive.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("a.bvh", make_bvh_text(3, frames=2))
    not_zip = tmp_path / "fake.zip"
    not_zip.write_text("hello")
    for name in [f"{archive}::missing.bvh", str(tmp_path / "nope.bvh"), f"{not_zip}::a.bvh",
                 f"{tmp_path / 'nope.zip'}::a.bvh", str(tmp_path)]:
        with pytest.raises(BVHError) as e:
            read_bvh(name)
        assert e.value.source == name and str(e.value).startswith(name)
        assert "cannot read file" in str(e.value) and "Errno" not in str(e.value)


# ------------------------------------------------------------------ malformed input

BASE = make_bvh_text(4, frames=5, parents=[-1, 0, 1, 0], end_sites=[2, 3], seed=1)
BASE_LINES = BASE.splitlines()


def line_no(pred, nth: int = 0) -> int:
    """1-based number of the nth line of BASE matching ``pred`` (a substring or a callable)."""
    test = pred if callable(pred) else (lambda s: pred in s)
    return [i + 1 for i, s in enumerate(BASE_LINES) if test(s)][nth]


FIRST_FRAME = line_no("Frame Time:") + 1  # frames are lines FIRST_FRAME .. FIRST_FRAME + 4


def edit(line: int, new: str | None = None, *, insert: str | None = None) -> str:
    """BASE with 1-based ``line`` replaced by ``new`` (None deletes it) or ``insert`` added before it."""
    lines = list(BASE_LINES)
    if insert is not None:
        lines.insert(line - 1, insert)
    elif new is None:
        del lines[line - 1]
    else:
        lines[line - 1] = new
    return "\n".join(lines) + "\n"


def frame_edit(k: int, fn) -> str:
    """BASE with the values of frame k (0-based) passed through ``fn(list_of_tokens)``."""
    line = FIRST_FRAME + k
    return edit(line, " ".join(fn(BASE_LINES[line - 1].split())))


def set_value(tokens, i, v):
    tokens = list(tokens)
    tokens[i] = v
    return tokens


OFFSET_J1 = line_no("OFFSET", 1)
CHANNELS_J1 = line_no("CHANNELS", 1)
LAST_HIER = line_no("MOTION") - 1  # the root's closing brace
J2_CLOSE = line_no(lambda s: s == "\t\t}")  # J0 > J1 > J2 (End Site), J0 > J3 (End Site)
J3_LINE = line_no("JOINT J3")

MALFORMED = {
    # name: (text, expected line, phrase in the message)
    "truncated-mid-hierarchy": (BASE[: BASE.index(BASE_LINES[OFFSET_J1 - 1]) + 12], OFFSET_J1, "no MOTION"),
    "truncated-mid-frame": (BASE[: BASE.index(BASE_LINES[FIRST_FRAME + 1]) + 20], FIRST_FRAME + 2,
                            "frame 3 has"),
    "truncated-after-frame": ("\n".join(BASE_LINES[: FIRST_FRAME + 1]) + "\n", FIRST_FRAME + 1,
                              "ends after 2 of the 5 frames"),
    "truncated-before-frames": ("\n".join(BASE_LINES[: FIRST_FRAME - 1]) + "\n", FIRST_FRAME - 1,
                                "ends after 0 of the 5 frames"),
    "truncated-before-frame-time": ("\n".join(BASE_LINES[: FIRST_FRAME - 2]) + "\n", FIRST_FRAME - 1,
                                    "missing 'Frame Time:'"),
    "offset-not-a-number": (edit(OFFSET_J1, "\t\tOFFSET 1.0 1.2.3 4.0"), OFFSET_J1, "'1.2.3' is not a number"),
    "joint-name-with-space": (edit(OFFSET_J1 - 2, BASE_LINES[OFFSET_J1 - 3] + " Arm"), OFFSET_J1 - 2, "has a space"),
    "offset-nan": (edit(OFFSET_J1, "\tOFFSET 0 nan 0"), OFFSET_J1, "'nan' is not a number"),
    "offset-overflow": (edit(OFFSET_J1, "\tOFFSET 0 1e999 0"), OFFSET_J1, "not a finite number"),
    "offset-underscore-digits": (edit(OFFSET_J1, "\tOFFSET 0 1_0 0"), OFFSET_J1, "'1_0' is not a number"),
    "offset-too-few": (edit(OFFSET_J1, "\tOFFSET 0 1"), OFFSET_J1, "OFFSET has 2 values"),
    "frame-not-a-number": (frame_edit(2, lambda t: set_value(t, 3, "1,5")), FIRST_FRAME + 2, "value 4 of frame 3"),
    "frame-first-line-not-a-number": (frame_edit(0, lambda t: set_value(t, 0, "abc")), FIRST_FRAME,
                                      "value 1 of frame 1"),
    "frame-missing-value-first-line": (frame_edit(0, lambda t: t[:-1]), FIRST_FRAME, "frame 1 has"),
    "frame-extra-value": (frame_edit(3, lambda t: t + ["1.0"]), FIRST_FRAME + 3, "frame 4 has"),
    "frame-extra-line": (BASE + BASE_LINES[-1] + "\n", FIRST_FRAME + 5, "more frame lines"),
    "frame-nan": (frame_edit(4, lambda t: set_value(t, 7, "nan")), FIRST_FRAME + 4, "value 8 is not a finite"),
    "frame-inf": (frame_edit(1, lambda t: set_value(t, 2, "-inf")), FIRST_FRAME + 1, "value 3 is not a finite"),
    "brace-missing-inner": (edit(J2_CLOSE), LAST_HIER - 1, "ends inside joint 'J0': missing '}'"),
    "brace-missing-last": (edit(LAST_HIER), LAST_HIER - 1, "missing '}'"),
    "brace-extra-at-end": (edit(LAST_HIER + 1, insert="}"), LAST_HIER + 1, "unexpected '}' after the hierarchy"),
    "brace-extra-inside": (edit(J3_LINE, insert="}"), J3_LINE + 1,
                           f"unexpected 'JOINT' after the hierarchy: the '}}' on line {J3_LINE} closed the root 'J0'"),
    "frames-absurd": (edit(FIRST_FRAME - 2, f"Frames: {10**9}"), FIRST_FRAME - 2, "absurd"),
    "frames-huge-digits": (edit(FIRST_FRAME - 2, "Frames: " + "9" * 5000), FIRST_FRAME - 2, "absurd"),
    "frames-negative": (edit(FIRST_FRAME - 2, "Frames: -5"), FIRST_FRAME - 2, "not a non-negative integer"),
    "frames-non-integer": (edit(FIRST_FRAME - 2, "Frames: 5.5"), FIRST_FRAME - 2, "not a non-negative integer"),
    "frames-unicode-digit": (edit(FIRST_FRAME - 2, "Frames: \u00b2"), FIRST_FRAME - 2, "not a non-negative integer"),
    "frames-missing": (edit(FIRST_FRAME - 2, "Frame: 5"), FIRST_FRAME - 2, "expected 'Frames:'"),
    "frame-time-zero": (edit(FIRST_FRAME - 1, "Frame Time: 0"), FIRST_FRAME - 1, "must be positive"),
    "frame-time-negative": (edit(FIRST_FRAME - 1, "Frame Time: -0.033"), FIRST_FRAME - 1, "must be positive"),
    "frame-time-nan": (edit(FIRST_FRAME - 1, "Frame Time: nan"), FIRST_FRAME - 1, "'nan' is not a number"),
    "frame-time-overflow": (edit(FIRST_FRAME - 1, "Frame Time: 1e999"), FIRST_FRAME - 1, "must be positive"),
    "frame-time-fullwidth-digits": (edit(FIRST_FRAME - 1, "Frame Time: \uff10.1"), FIRST_FRAME - 1, "is not a number"),
    "frame-time-text": (edit(FIRST_FRAME - 1, "Frame Time: fast"), FIRST_FRAME - 1, "not a number"),
    "channel-unknown": (edit(CHANNELS_J1, "\tCHANNELS 3 Zrotation Wrotation Yrotation"), CHANNELS_J1,
                        "unknown channel 'Wrotation'"),
    "channel-count-7": (edit(CHANNELS_J1, "\tCHANNELS 7 Xposition Yposition Zposition Zrotation Xrotation "
                                          "Yrotation Xrotation"), CHANNELS_J1, "channel count must be 0-6, found '7'"),
    "channel-count-unicode": (edit(CHANNELS_J1, "\tCHANNELS \u00b2 Zrotation Yrotation"), CHANNELS_J1,
                              "channel count must be 0-6"),
    "channel-count-huge": (edit(CHANNELS_J1, "\tCHANNELS " + "9" * 5000), CHANNELS_J1, "channel count must be 0-6"),
    "channel-repeated": (edit(CHANNELS_J1, "\tCHANNELS 3 Zrotation Xrotation Zrotation"), CHANNELS_J1,
                         "repeated channel 'Zrotation'"),
    "channel-list-short": (edit(CHANNELS_J1, "\tCHANNELS 3 Zrotation Xrotation"), CHANNELS_J1,
                           "declares 3 channels for joint 'J1' but lists 2"),
    "duplicate-joint-name": (edit(line_no("JOINT J3"), "\tJOINT J1"), line_no("JOINT J3"),
                             "duplicate joint name 'J1'"),
    "second-end-site": (edit(line_no("End Site", 1), insert="\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0 1 0\n\t\t}"),
                        line_no("End Site", 1) + 4, "second End Site in joint 'J3'"),
    "no-hierarchy-keyword": (edit(1, "HIERARCHIE"), 1, "expected 'HIERARCHY'"),
    "no-root": (edit(2, "JOINT J0"), 2, "expected 'ROOT'"),
    "missing-open-brace": (edit(line_no("JOINT J1") + 1, "\t"), line_no("JOINT J1") + 2, "expected '{'"),
    # a token that starts its own line is reported on that line, not on the previous token's
    "offset-nan-on-next-line": (edit(OFFSET_J1, "\tOFFSET\nnan 0 0"), OFFSET_J1, "OFFSET has 0 values, expected 3 (then 'nan')"),
    "offset-too-few-over-two-lines": (edit(OFFSET_J1, "\tOFFSET 0\n1"), OFFSET_J1, "OFFSET has 2 values"),
    "channel-count-on-next-line": (edit(CHANNELS_J1, "\tCHANNELS\n9 Zrotation Xrotation Yrotation"),
                                   CHANNELS_J1 + 1, "channel count must be 0-6, found '9'"),
    "channel-repeated-on-next-line": (edit(CHANNELS_J1, "\tCHANNELS 3 Zrotation Xrotation\nZrotation"),
                                      CHANNELS_J1 + 1, "repeated channel 'Zrotation'"),
    "channel-list-short-over-two-lines": (edit(CHANNELS_J1, "\tCHANNELS 3\nZrotation Xrotation"), CHANNELS_J1,
                                          "declares 3 channels for joint 'J1' but lists 2"),
    "joint-name-missing-before-open": (edit(J3_LINE, "\tJOINT"), J3_LINE + 1, "missing joint name"),
    "joint-name-missing-before-close": (edit(LAST_HIER, insert="\tJOINT"), LAST_HIER + 1, "missing joint name"),
    "frames-at-the-limit-are-not-absurd": (edit(FIRST_FRAME - 2, f"Frames: {bvh_mod.MAX_JOINT_FRAMES // 4}"),
                                           FIRST_FRAME + 4, f"ends after 5 of the {bvh_mod.MAX_JOINT_FRAMES // 4} frames"),
    "frames-past-the-joint-frames-bound": (edit(FIRST_FRAME - 2, f"Frames: {bvh_mod.MAX_JOINT_FRAMES // 4 + 1}"),
                                           FIRST_FRAME - 2, "frames of 4 joints is more than"),
    "frame-hash-is-not-a-comment": (frame_edit(1, lambda t: set_value(t, 2, "#5")), FIRST_FRAME + 1,
                                    "value 3 of frame 2, '#5', is not a number"),
    "unexpected-token-on-its-own-line": (edit(line_no("End Site", 1), insert="\t\tFOO"), line_no("End Site", 1),
                                         "expected 'JOINT', 'End Site' or '}', found 'FOO'"),
    "hierarchy-ends-after-root-keyword": ("HIERARCHY\nROOT\nMOTION\nFrames: 0\nFrame Time: 0.1\n", 2,
                                          "unexpected end of hierarchy, expected joint name"),
    "hierarchy-empty": ("MOTION\nFrames: 0\nFrame Time: 0.1\n", 1, "expected 'HIERARCHY'"),
    "empty-file": ("", 1, "the file is empty: no MOTION section"),
    "another-format": ("ply\nformat ascii 1.0\n", 1, "not a BVH file: it begins with 'ply', not HIERARCHY"),
    "utf-16-read-as-utf-8": ("HIERARCHY\nROOT A\n".encode("utf-16-le").decode("utf-8"), 1, "looks like UTF-16"),
    "ends-inside-a-nested-joint": ("HIERARCHY\nROOT A\n{\n OFFSET 0 0 0\n CHANNELS 0\n JOINT B\n {\n  OFFSET 0 0 0\n"
                                   "  CHANNELS 0\nMOTION\nFrames: 0\nFrame Time: 0.1\n", 9,
                                   "hierarchy ends inside joint 'B': missing '}'"),
    "frame-time-states-the-range": (edit(FIRST_FRAME - 1, "Frame Time: 20"), FIRST_FRAME - 1,
                                    "within 0.0001-10 s (0.1-10000 fps), found '20'"),
    "header-quotes-40-characters": (edit(FIRST_FRAME - 2, "Frame: " + "x" * 60), FIRST_FRAME - 2,
                                    f"expected 'Frames:', found {('Frame: ' + 'x' * 60)[:40]!r}"),
    "frame-values-without-channels": (
        "HIERARCHY\nROOT A\n{\n OFFSET 0 0 0\n CHANNELS 0\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n\n1\n", 11,
        "frame values given but the skeleton has no channels"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_input_names_source_line_and_problem(case):
    text, line, phrase = MALFORMED[case]
    assert text != BASE
    with pytest.raises(BVHError) as info:
        parse_bvh(text, "bad.bvh")
    e = info.value
    assert e.source == "bad.bvh"
    assert e.line == line, f"{case}: reported line {e.line}, expected {line}: {e}"
    assert phrase in e.problem, f"{case}: {phrase!r} not in {e.problem!r}"
    assert str(e).startswith(f"bad.bvh, line {line}: ")


def test_offset_values_may_continue_on_the_next_line():
    m = parse_bvh(edit(OFFSET_J1, "\tOFFSET 0.5\n1 -2"))
    np.testing.assert_array_equal(m.skeleton.offsets[1], [0.5, 1, -2])


def test_text_without_a_name_is_called_string():
    assert parse_bvh(BASE).source == "<string>"
    with pytest.raises(BVHError, match="^<string>, line 1: "):
        parse_bvh("HIERARCHIE\n" + BASE)


def test_frame_counts_saturate_past_18_digits():
    assert bvh_mod._non_negative_int("9" * 18) == 10**18 - 1
    assert bvh_mod._non_negative_int("9" * 19) == 10**18
    assert bvh_mod._non_negative_int("9" * 5000) == 10**18
    assert bvh_mod._non_negative_int("0") == 0
    assert bvh_mod._non_negative_int("-1") is None


def test_error_without_a_line_names_only_the_source():
    assert str(BVHError("a.bvh", None, "broken")) == "a.bvh: broken"
    assert str(BVHError("a.bvh", 3, "broken")) == "a.bvh, line 3: broken"


def test_unexpected_loadtxt_error_is_a_bvh_error(monkeypatch):
    """A frame-table error that names no value still says which file it is in."""
    def fail(*args, **kwargs):
        raise ValueError("something else went wrong")
    monkeypatch.setattr(bvh_mod.np, "loadtxt", fail)
    with pytest.raises(BVHError) as info:
        parse_bvh(BASE, "bad.bvh")
    assert info.value.source == "bad.bvh" and info.value.line is None
    assert str(info.value) == "bad.bvh: bad frame values: something else went wrong"


@pytest.mark.parametrize("ft", [bvh_mod.MIN_FRAME_TIME, bvh_mod.MAX_FRAME_TIME])
def test_frame_time_limits_are_accepted(ft):
    m = parse_bvh(edit(FIRST_FRAME - 1, f"Frame Time: {ft!r}"))
    assert m.frame_time == ft


def test_base_text_is_valid():
    """The malformed cases differ from a file that parses (so each case tests one problem)."""
    m = parse_bvh(BASE, "bad.bvh")
    assert m.num_frames == 5 and m.skeleton.names == ["J0", "J1", "J2", "J3"]
    assert [e is not None for e in m.skeleton.end_sites] == [False, False, True, True]
    # the edit helpers themselves: frame lines are where the tests think they are
    assert len(BASE_LINES[FIRST_FRAME - 1].split()) == m.skeleton.num_channels
    assert BASE_LINES[FIRST_FRAME - 2].startswith("Frame Time:")
    assert BASE_LINES[LAST_HIER - 1] == "}" and BASE_LINES[LAST_HIER] == "MOTION"
    assert BASE_LINES[J2_CLOSE - 2] == "\t\t\t}" and BASE_LINES[J2_CLOSE] == "\t}"


def test_multiple_roots_and_trailing_blank_lines_are_fine():
    text = make_bvh_text(5, parents=[-1, 0, -1, 2, 2], frames=3, seed=3) + "\n\n  \n"
    m = parse_bvh(text)
    assert list(m.skeleton.parents) == [-1, 0, -1, 2, 2]
    assert m.num_frames == 3


# ------------------------------------------------------------------ atomic writes

def _motion() -> Motion:
    return parse_bvh(make_bvh_text(4, frames=5, seed=14), "m.bvh")


def _dir_state(path):
    return sorted(p.name for p in path.parent.iterdir()), path.read_bytes()


def test_write_bvh_with_bad_values_leaves_old_file(tmp_path):
    target = tmp_path / "out.bvh"
    write_bvh(target, _motion())
    before = _dir_state(target)
    for bad in [np.zeros((5, 3)), np.zeros(7), np.full((5, _motion().values.shape[1]), np.nan)]:
        m = _motion()
        m.values = bad
        with pytest.raises(ValueError, match="m.bvh"):
            write_bvh(target, m)
        assert _dir_state(target) == before


def test_write_failing_midway_removes_temp_file(tmp_path, monkeypatch):
    target = tmp_path / "out.bvh"
    target.write_text("old contents\n")
    before = _dir_state(target)
    # text that cannot be encoded: the temporary file is created, then writing it fails
    import dcmm.io.bvhwrite
    monkeypatch.setattr(dcmm.io.bvhwrite, "format_bvh", lambda *a: "HIERARCHY\n\udc80")
    with pytest.raises(UnicodeEncodeError):
        write_bvh(target, _motion())
    assert _dir_state(target) == before


def test_failing_rename_removes_temp_file(tmp_path, monkeypatch):
    target = tmp_path / "out.bvh"
    target.write_text("old contents\n")
    before = _dir_state(target)

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_bvh(target, _motion())
    monkeypatch.undo()
    assert _dir_state(target) == before


def test_atomic_path_success_replaces_and_has_normal_permissions(tmp_path):
    target = tmp_path / "sub" / "out.bvh"
    write_bvh(target, _motion())
    write_bvh(target, _motion())  # replacing an existing file works too
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.bvh"]
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask
    assert_same_motion(read_bvh(target), _motion())
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("crash")
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.bvh"]
    assert_same_motion(read_bvh(target), _motion())


def test_atomic_path_names_a_folder_or_a_file_in_the_way(tmp_path):
    (tmp_path / "folder").mkdir()
    (tmp_path / "afile").write_text("kept")
    with pytest.raises(IsADirectoryError, match="is a folder") as e:
        write_bvh(tmp_path / "folder", _motion())
    assert ".tmp" not in str(e.value)  # the message names the user's path, not the temporary file
    with pytest.raises(NotADirectoryError, match="afile is a file, not a folder"):
        write_bvh(tmp_path / "afile" / "x.bvh", _motion())
    assert list((tmp_path / "folder").iterdir()) == [] and (tmp_path / "afile").read_text() == "kept"


def test_atomic_path_with_a_mode_holds_it_from_creation_whatever_the_umask(tmp_path):
    """A secret (the server's token file) is 0600 while it is written and after the rename, even under umask 0,
    where an ordinary file would be 0666."""
    import stat

    old = os.umask(0)
    try:
        with atomic_path(tmp_path / "secret.json", mode=0o600) as tmp:
            while_written = stat.S_IMODE(tmp.stat().st_mode)
            tmp.write_text("token")
        with atomic_path(tmp_path / "plain.json") as tmp:
            tmp.write_text("{}")
    finally:
        os.umask(old)
    assert while_written == 0o600 and stat.S_IMODE((tmp_path / "secret.json").stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "plain.json").stat().st_mode) == 0o666
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.json", "secret.json"]


def test_atomic_write_text_and_bytes_write_what_they_are_given(tmp_path):
    """The text as UTF-8 whatever the locale says, the bytes as they are, and a text file's mode when asked."""
    import stat

    from dcmm.io.files import atomic_write_bytes, atomic_write_text

    atomic_write_text(tmp_path / "t.json", '{"name": "Hüfte ä 歩く"}')
    assert (tmp_path / "t.json").read_bytes() == '{"name": "Hüfte ä 歩く"}'.encode("utf-8")
    atomic_write_bytes(tmp_path / "b.bin", bytes(range(256)))
    assert (tmp_path / "b.bin").read_bytes() == bytes(range(256))
    old = os.umask(0)
    try:
        atomic_write_text(tmp_path / "secret.json", "token", mode=0o600)
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "secret.json").stat().st_mode) == 0o600
    assert (tmp_path / "secret.json").read_text() == "token"


def test_blank_lines_and_any_letter_case_read_as_blender_reads_them():
    """Blank lines in the motion section and keywords or channel names in another case (which Blender's
    importer and three.js read) give the same motion; the writer writes the usual form."""
    text = BASE.replace("MOTION\n", "MOTION\n\n").replace("Frame Time:", "\nframe time:")
    frames = text.split("frame time:")[1].split("\n")
    text = text.split("frame time:")[0] + "frame time:" + "\n\n".join(frames)  # a blank line between frames
    for word in ("HIERARCHY", "ROOT", "JOINT", "OFFSET", "CHANNELS", "End Site", "MOTION", "Frames:",
                 "Zrotation", "Xposition"):
        text = text.replace(word, word.lower())
    assert text != BASE and "\n\n" in text.split("motion")[1]
    got, want = parse_bvh(text, "odd.bvh"), parse_bvh(BASE, "base.bvh")
    assert_same_motion(got, want)
    assert format_bvh(got) == format_bvh(want)


def test_control_characters_neither_end_a_line_nor_shift_line_numbers():
    """A form feed or U+2028 inside a frame separates values (as whitespace does) without ending the line,
    so an error further down names the line a text editor shows."""
    lines = BASE.splitlines()
    lines[FIRST_FRAME - 1] = lines[FIRST_FRAME - 1].replace(" ", "\f", 1)
    lines[FIRST_FRAME] = lines[FIRST_FRAME].replace(" ", "\u2028", 1)
    got = parse_bvh("\n".join(lines) + "\n")
    assert_same_motion(got, parse_bvh(BASE))
    lines[FIRST_FRAME + 2] = " ".join(set_value(lines[FIRST_FRAME + 2].split(), 1, "x"))
    with pytest.raises(BVHError) as e:
        parse_bvh("\n".join(lines) + "\n", "cc.bvh")
    assert e.value.line == FIRST_FRAME + 3 and "value 2 of frame 4" in e.value.problem, str(e.value)


def test_offsets_and_frame_time_read_back_exactly():
    """Offsets are written with the fewest digits that read back as the same float, however small or long
    (a captured file's 1.87007e-05 stays itself; 9 fixed decimals made it 1.8701e-05)."""
    m = _two_joint_motion(np.zeros((2, 9)), frame_time=1 / 24)
    m.skeleton.offsets = np.array([[0.0, 1.87007e-05, 1e-10], [123456.789012345, -0.1, 1 / 3]])
    m.skeleton.end_sites[1] = np.array([0.0, 1 / 7, 5e-7])
    back = parse_bvh(format_bvh(m))
    assert np.array_equal(back.skeleton.offsets, m.skeleton.offsets)
    assert np.array_equal(back.skeleton.end_sites[1], m.skeleton.end_sites[1])
    assert back.frame_time == 1 / 24


def test_a_byte_order_mark_is_read_past_by_every_reader(tmp_path):
    """A UTF-8 BOM (as some exporters write) is no part of the text: read_bvh, a folder and a zip alike."""
    from dcmm.io.files import iter_bvh_sources

    folder = tmp_path / "takes"
    folder.mkdir()
    (folder / "b.bvh").write_bytes(b"\xef\xbb\xbf" + BASE.encode())
    with zipfile.ZipFile(tmp_path / "z.zip", "w") as zf:
        zf.writestr("in/b.bvh", b"\xef\xbb\xbf" + BASE.encode())
    assert_same_motion(read_bvh(folder / "b.bvh"), parse_bvh(BASE))
    texts = dict(iter_bvh_sources([folder, tmp_path / "z.zip"]))
    assert sorted(texts.values()) == [BASE, BASE], list(texts)


def test_no_reader_takes_more_than_the_bound(tmp_path, monkeypatch):
    """A file or a zip member is refused past MAX_BVH_BYTES, naming it, without being read whole
    (/dev/zero is infinite; a zip member is refused by the size its archive declares, before inflating)."""
    from dcmm.errors import InputError
    from dcmm.io import files
    from dcmm.io.files import iter_bvh_sources

    monkeypatch.setattr(files, "MAX_BVH_BYTES", len(BASE.encode()))
    ok, big = tmp_path / "ok.bvh", tmp_path / "big.bvh"
    ok.write_text(BASE)
    big.write_text(BASE + "\n")
    assert_same_motion(read_bvh(ok), parse_bvh(BASE))  # exactly the bound is taken
    with pytest.raises(InputError, match=r"big\.bvh: larger than"):
        read_bvh(big)
    with zipfile.ZipFile(tmp_path / "z.zip", "w") as zf:
        zf.writestr("a.bvh", BASE + "\n")
    with pytest.raises(InputError, match=r"z\.zip::a\.bvh: larger than"):
        list(iter_bvh_sources([tmp_path / "z.zip"]))
    if os.path.exists("/dev/zero"):
        with pytest.raises(InputError, match="/dev/zero: larger than"):
            read_bvh("/dev/zero")


def test_a_tiny_file_cannot_declare_a_huge_take():
    """Joints x frames is bounded where the count is read: 200 joints of no channels and 10M declared
    frames (a 7 KB file) would have made gigabytes of arrays downstream."""
    joints = "".join(f"JOINT J{k}\n{{\nOFFSET 0 1 0\nCHANNELS 0\n}}\n" for k in range(199))
    text = f"HIERARCHY\nROOT R\n{{\nOFFSET 0 0 0\nCHANNELS 0\n{joints}}}\nMOTION\nFrames: 10000000\nFrame Time: 0.1\n"
    with pytest.raises(BVHError, match="10000000 frames of 200 joints is more than") as e:
        parse_bvh(text, "tiny.bvh")
    assert e.value.line == text.splitlines().index("Frames: 10000000") + 1


def test_a_hierarchy_of_many_megabytes_is_refused_before_it_is_tokenized(monkeypatch):
    monkeypatch.setattr(bvh_mod, "MAX_HIERARCHY_CHARS", sum(map(len, BASE.split("MOTION")[0].split("\n"))))
    assert_same_motion(parse_bvh(BASE), parse_bvh(BASE))
    with pytest.raises(BVHError, match="hierarchy before MOTION is over"):
        parse_bvh(BASE.replace("HIERARCHY", "HIERARCHY "), "wide.bvh")


def _three_js_world_positions(motion) -> np.ndarray:
    """World joint positions as three.js's BVHLoader builds them: a joint's translation is its OFFSET plus
    its position channels (it adds the two; DCMM and Blender take the channels in place of the OFFSET)."""
    from dcmm.kinematics import forward_kinematics, motion_to_local

    lrot, lpos = motion_to_local(motion)
    sk = motion.skeleton
    for j, chans in enumerate(sk.channels):
        if any(c.endswith("position") for c in chans):
            lpos[:, j] += sk.offsets[j]
    return forward_kinematics(sk.parents, lrot, lpos)[1]


def test_rotations_only_plays_in_three_js_as_dcmm_reads_it():
    """The shared data's layout (position channels equal to the offsets on every joint) plays in three.js
    with every bone twice as long; written --rotations-only, three.js and DCMM agree to the written digits."""
    from dcmm.io.bvhwrite import root_positions_only
    from dcmm.kinematics import forward_kinematics, motion_to_local

    sk = bvh_mod.Skeleton(names=["Root", "Hips", "Chest", "Head"], parents=np.array([-1, 0, 1, 2]),
                          offsets=np.array([[0.0, 0, 0], [4.6, 91.5, -427.2], [0, 15.7, 0], [0, 20.0, 1e-6]]),
                          channels=[("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")] * 4,
                          end_sites=[None, None, None, np.array([0.0, 10.0, 0.0])])
    rng = np.random.default_rng(0)
    values = np.zeros((5, 24))
    values[:, 6:9] = [4.6, 91.5, -427.2] + rng.normal(0, 30, (5, 3))  # the hips travel
    for j in range(4):
        values[:, 6 * j + 3:6 * j + 6] = rng.normal(0, 20, (5, 3))
        if j >= 2:
            values[:, 6 * j:6 * j + 3] = sk.offsets[j]  # constant translations, as the shared data writes them
    values[:, 0:3] = 0.0
    m = Motion(sk, 1 / 30, values)
    dcmm_world = forward_kinematics(sk.parents, *motion_to_local(m))[1]
    assert np.abs(_three_js_world_positions(m) - dcmm_world).max() > 100  # the model's layout: doubled bones
    text = format_bvh(m, rotations_only=True)
    back = parse_bvh(text)
    assert back.skeleton.channels[2] == ("Zrotation", "Xrotation", "Yrotation") and len(back.skeleton.channels[1]) == 6
    assert np.array_equal(back.skeleton.offsets[1], [0, 0, 0])  # the moving root: channels alone
    assert np.abs(_three_js_world_positions(back) - dcmm_world).max() < 1e-6  # the frame values' 10 digits
    np.testing.assert_allclose(forward_kinematics(sk.parents, *motion_to_local(back))[1], dcmm_world, atol=1e-6)
    assert root_positions_only(Motion(sk, 1 / 30, values[:0])).skeleton.offsets[1].tolist() == [4.6, 91.5, -427.2]


def test_sources_name_zip_members_and_read_each_file_once(tmp_path):
    """``archive.zip::take.bvh`` is a source as it is a key; a file named twice (its folder and itself,
    another spelling) is one take, not two."""
    from dcmm.io.files import iter_bvh_sources

    (tmp_path / "takes").mkdir()
    (tmp_path / "takes" / "a.bvh").write_text(BASE)
    with zipfile.ZipFile(tmp_path / "z.zip", "w") as zf:
        zf.writestr("in/b.bvh", BASE)
        zf.writestr("in/c.bvh", BASE)
    names = [n for n, _ in iter_bvh_sources([tmp_path / "takes", tmp_path / "takes" / "a.bvh",
                                             f"{tmp_path}/takes/../takes/a.bvh", f"{tmp_path / 'z.zip'}::in/b.bvh"])]
    assert names == [str(tmp_path / "takes" / "a.bvh"), f"{tmp_path / 'z.zip'}::in/b.bvh"]


def test_a_brace_on_the_joints_line_and_a_name_on_its_own_line_read():
    """``ROOT Hips {`` (one line) is no name with a space; ``JOINT`` then ``Left Arm`` on the next line is."""
    one_line = re.sub(r"(ROOT|JOINT) (\w+)\n(\s*)\{", r"\1 \2 {", BASE)
    assert one_line != BASE
    assert_same_motion(parse_bvh(one_line), parse_bvh(BASE))
    split = BASE.replace("JOINT J1\n", "JOINT\nLeft Arm\n")
    with pytest.raises(BVHError) as e:
        parse_bvh(split, "sp.bvh")
    assert e.value.line == BASE.splitlines().index("\tJOINT J1") + 2
    assert e.value.problem == ("joint name 'Left Arm' has a space: BVH names are one word (Blender's importer reads "
                               "it as 'Left_Arm'); write it so in the file")


@pytest.mark.parametrize("newline", ["\r\n", "\r"])
def test_crlf_and_cr_files_read_with_the_lines_an_editor_shows(newline):
    bad = frame_edit(3, lambda t: set_value(t, 1, "x"))
    with pytest.raises(BVHError) as want:
        parse_bvh(bad)
    with pytest.raises(BVHError) as got:
        parse_bvh(bad.replace("\n", newline))
    assert got.value.line == want.value.line == FIRST_FRAME + 3
    assert_same_motion(parse_bvh(BASE.replace("\n", newline)), parse_bvh(BASE))


def test_the_last_frame_and_lines_past_the_frames_are_checked_where_they_are():
    lines = BASE.splitlines()
    short_last = "\n".join(lines[:-1] + [" ".join(lines[-1].split()[:-1])]) + "\n"
    with pytest.raises(BVHError, match="frame 5 has") as e:
        parse_bvh(short_last)
    assert e.value.line == FIRST_FRAME + 4
    extra = BASE + lines[-1] + "\n1 2 3\n"  # two lines past the 5 frames, the second of another length
    with pytest.raises(BVHError, match="more frame lines than the 5") as e:
        parse_bvh(extra)
    assert e.value.line == FIRST_FRAME + 5


def test_the_hierarchy_bound_names_file_line_and_size(monkeypatch):
    monkeypatch.setattr(bvh_mod, "MAX_HIERARCHY_CHARS", 3 << 20)
    wide = BASE.replace("HIERARCHY\n", "HIERARCHY\n" + " " * (3 << 20) + "\n")
    with pytest.raises(BVHError) as e:
        parse_bvh(wide, "wide.bvh")
    assert (e.value.source, e.value.line) == ("wide.bvh", wide.splitlines().index("MOTION") + 1)
    assert e.value.problem == "the hierarchy before MOTION is over 3 MB of text: not a plausible skeleton"


def test_euler_order_completes_a_hinges_axes_after_its_own():
    sk = bvh_mod.Skeleton(names=["A", "B", "C", "D"], parents=np.array([-1, 0, 1, 2]), offsets=np.zeros((4, 3)),
                          channels=[("Xposition", "Zrotation", "Xrotation", "Yrotation"), ("Xrotation",),
                                    ("Zrotation", "Xrotation"), ("Yposition",)], end_sites=[None] * 4)
    assert [sk.euler_order(j) for j in range(4)] == ["ZXY", "XYZ", "ZXY", None]
    assert [sk.rotation_order(j) for j in range(4)] == ["ZXY", "X", "ZX", None]
    sk.channels[1] = ("Yrotation",)
    assert sk.euler_order(1) == "YXZ"


def test_root_positions_only_keeps_its_source_and_a_one_frame_take():
    from dcmm.io.bvhwrite import root_positions_only

    m = parse_bvh(make_bvh_text(4, frames=5, channels=6, seed=1), "base.bvh")
    one = Motion(m.skeleton, m.frame_time, m.values[:1], "one.bvh")
    for motion in (m, one):
        r = root_positions_only(motion)
        assert r.source == motion.source and r.num_frames == motion.num_frames
        np.testing.assert_array_equal(motion_to_local_pair(r), motion_to_local_pair(motion))


def motion_to_local_pair(motion) -> np.ndarray:
    from dcmm.kinematics import motion_to_local

    lrot, lpos = motion_to_local(motion)
    return np.concatenate([lrot.ravel(), lpos.ravel()])


def test_write_bvh_writes_the_layout_asked_for(tmp_path):
    m = parse_bvh(make_bvh_text(4, frames=5, channels=6, seed=1))  # position channels on every joint
    assert format_bvh(m, rotations_only=True) != format_bvh(m)
    write_bvh(tmp_path / "a.bvh", m, rotations_only=True)
    write_bvh(tmp_path / "b.bvh", m)
    assert (tmp_path / "a.bvh").read_text() == format_bvh(m, rotations_only=True)
    assert (tmp_path / "b.bvh").read_text() == format_bvh(m)
