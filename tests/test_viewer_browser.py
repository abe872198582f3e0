"""Tests for dcmm.viewer: the page is written correctly and really plays in headless Chromium.

The browser tests need ``/usr/bin/chromium`` and Playwright for Python (its own browser
downloads are never used); they are skipped with a reason when either is missing.
"""

from __future__ import annotations

import io
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from dcmm.viewer import render_viewer_html, write_viewer_page, write_viewer_page_from_files

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
LOCAL_SCHEMES = ("file:", "data:", "blob:", "about:")
PAGE_TIMEOUT_MS = 60_000

# Clip colours of the page's palette (first two), for "is the skeleton drawn" checks.
ORANGE = (0xFF, 0x9F, 0x43)
CYAN = (0x48, 0xDB, 0xFB)


# ---------------------------------------------------------------- BVH fixtures (by hand)

def _frame_lines(n_frames: int, n_channels: int, step: float) -> str:
    """Frame rows: root walks along X and every rotation channel swings a little."""
    rows = []
    for f in range(n_frames):
        values = [5.0 * f, 90.0, 0.0] + [step * f] * (n_channels - 3)
        rows.append(" ".join(f"{v:g}" for v in values))
    return "\n".join(rows)


# 5 joints (Hips, Spine, Head, LeftLeg, RightLeg) + 3 End Sites, 5 frames at 20 fps.
FIVE_JOINT_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 25 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Head
    {
      OFFSET 0 30 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 15 0
      }
    }
  }
  JOINT LeftLeg
  {
    OFFSET 10 -5 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -85 0
    }
  }
  JOINT RightLeg
  {
    OFFSET -10 -5 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -85 0
    }
  }
}
MOTION
Frames: 5
Frame Time: 0.05
""" + _frame_lines(5, 18, 4.0) + "\n"

# 3 joints in a chain + 1 End Site, 7 frames at 10 fps.
THREE_JOINT_BVH = """HIERARCHY
ROOT Pelvis
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Chest
\t{
\t\tOFFSET 0 40 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tJOINT Neck
\t\t{
\t\t\tOFFSET 0 30 0
\t\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 20 0
\t\t\t}
\t\t}
\t}
}
MOTION
Frames: 7
Frame Time: 0.1
""" + _frame_lines(7, 12, -3.0) + "\n"


# ---------------------------------------------------------------- browser helpers

@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} not found: browser tests need the Debian chromium package")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright for Python is not installed")
    with sync_api.sync_playwright() as playwright:
        instance = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield instance
        instance.close()


class ViewerPage:
    """A page opened on a viewer file, recording every non-local request and page error."""

    def __init__(self, browser, path: Path):
        self.page = browser.new_page(viewport={"width": 960, "height": 600})
        self.remote_requests: list[str] = []
        self.page_errors: list[str] = []
        self.page.on("request", self._on_request)
        self.page.on("pageerror", lambda err: self.page_errors.append(str(err)))
        self.page.route("**/*", self._route)
        self.page.goto(path.as_uri())
        self.page.wait_for_function(
            "() => window.dcmmViewer && (window.dcmmViewer.ready || window.dcmmViewer.error !== null)",
            timeout=PAGE_TIMEOUT_MS,
        )

    def _on_request(self, request) -> None:
        if not request.url.startswith(LOCAL_SCHEMES):
            self.remote_requests.append(request.url)

    def _route(self, route) -> None:
        if route.request.url.startswith(LOCAL_SCHEMES):
            route.continue_()
        else:
            self.remote_requests.append(route.request.url)
            route.abort()

    def state(self) -> dict:
        return self.page.evaluate(
            "() => ({ready: dcmmViewer.ready, clips: dcmmViewer.clips, error: dcmmViewer.error})"
        )

    def dataset(self) -> dict:
        return json.loads(self.page.evaluate("() => document.body.dataset.viewer"))

    def set_frame(self, i: int) -> int:
        return self.page.evaluate(f"() => window.dcmmViewer.setFrame({int(i)})")

    def frame_text(self) -> str:
        return self.page.inner_text("#frame-text")

    def canvas_pixels(self) -> np.ndarray:
        """The canvas as an (N, 3) array of RGB pixels."""
        from PIL import Image

        png = self.page.locator("#dcmm-canvas").screenshot()
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).reshape(-1, 3).astype(int)

    def close(self) -> None:
        self.page.close()


@pytest.fixture
def open_viewer(browser):
    pages: list[ViewerPage] = []

    def _open(path: Path) -> ViewerPage:
        pages.append(ViewerPage(browser, path))
        return pages[-1]

    yield _open
    for page in pages:
        page.close()


def _count_near(pixels: np.ndarray, colour, tol=40) -> int:
    return int((np.abs(pixels - np.array(colour)).max(axis=1) <= tol).sum())


def _assert_loaded(viewer: ViewerPage) -> dict:
    state = viewer.state()
    assert state["error"] is None, state["error"]
    assert state["ready"] is True
    assert viewer.page_errors == []
    assert viewer.remote_requests == []
    assert viewer.dataset() == state
    return state


# ---------------------------------------------------------------- browser tests

def test_single_clip_loads_and_draws(tmp_path, open_viewer):
    page = write_viewer_page([("walker", FIVE_JOINT_BVH)], tmp_path / "one.html", title="One clip")
    viewer = open_viewer(page)
    state = _assert_loaded(viewer)
    (clip,) = state["clips"]
    assert clip["name"] == "walker"
    assert clip["bones"] == 5 + 3  # BVHLoader makes a bone per joint and per End Site
    assert clip["joints"] == 5
    assert clip["frames"] == 5
    assert clip["frameTime"] == pytest.approx(0.05)
    assert viewer.page.title() == "One clip"

    viewer.set_frame(0)  # pause the autoplay for a deterministic picture
    pixels = viewer.canvas_pixels()
    assert len(np.unique(pixels, axis=0)) > 1, "canvas is blank"
    assert _count_near(pixels, ORANGE) > 50, "no skeleton-coloured pixels on the canvas"


# Every joint with position channels equal to its OFFSET, as the shared data's files (and DCMM's
# exports of them) have: the channels are the joint's translation, not an addition to the OFFSET.
POSITIONED_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 25 0
    CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 20 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.1
0 90 0 0 0 0 0 25 0 0 0 0
10 90 0 0 0 0 0 25 0 0 0 0
"""


def test_position_channels_are_the_joints_translation(tmp_path, open_viewer):
    """A joint's position channels place it at that translation from its parent (as dcmm.kinematics and
    Blender read them), not at OFFSET + channels: limbs keep their length against the root's path."""
    viewer = open_viewer(write_viewer_page([("positioned", POSITIONED_BVH)], tmp_path / "p.html"))
    _assert_loaded(viewer)
    for frame, root_x in ((0, 0.0), (1, 10.0)):
        viewer.set_frame(frame)
        joints = viewer.page.evaluate("() => window.dcmmViewer.jointPositions(0)")
        hips, spine = np.array(joints["Hips"]), np.array(joints["Spine"])
        assert np.linalg.norm(spine - hips) == pytest.approx(25.0, abs=1e-3)  # not 50
        assert spine[1] - hips[1] == pytest.approx(25.0, abs=1e-3)
    first, second = (np.array(viewer.page.evaluate(f"() => (window.dcmmViewer.setFrame({f}), "
                                                    "window.dcmmViewer.jointPositions(0).Hips)")) for f in (0, 1))
    assert np.linalg.norm(second - first) == pytest.approx(10.0, abs=1e-3)  # the root moves 10 units


def test_two_clips_side_by_side(tmp_path, open_viewer):
    clips = [("five", FIVE_JOINT_BVH), ("three", THREE_JOINT_BVH)]
    viewer = open_viewer(write_viewer_page(clips, tmp_path / "two.html"))
    state = _assert_loaded(viewer)
    assert [(c["name"], c["bones"], c["frames"]) for c in state["clips"]] == [("five", 8, 5), ("three", 4, 7)]
    assert state["clips"][1]["frameTime"] == pytest.approx(0.1)

    labels = viewer.page.locator(".clip-label")
    assert labels.count() == 2
    left, right = (labels.nth(i).bounding_box() for i in range(2))
    assert left["x"] < right["x"], "clips are not laid out left to right"

    viewer.set_frame(0)
    pixels = viewer.canvas_pixels()
    assert _count_near(pixels, ORANGE) > 50, "first clip not drawn"
    assert _count_near(pixels, CYAN) > 50, "second clip not drawn"
    # The timeline runs at the finest frame time (0.05 s) over the longest clip (0.6 s);
    # each clip shows the frame of its own frame time, holding its last frame at the end.
    assert viewer.frame_text().startswith("Frame 0 / 12 ")
    viewer.set_frame(6)
    assert "frame 4 / 4" in labels.nth(0).inner_text()
    assert "frame 3 / 6" in labels.nth(1).inner_text()


def test_page_makes_no_network_request(tmp_path, open_viewer):
    html = render_viewer_html([("a", FIVE_JOINT_BVH)])
    assert not re.search(r"""(src|href)\s*=\s*["']https?:""", html)
    viewer = open_viewer(write_viewer_page([("a", FIVE_JOINT_BVH)], tmp_path / "net.html"))
    _assert_loaded(viewer)
    viewer.set_frame(2)
    viewer.page.evaluate("() => new Promise((done) => { let k = 0; const f = () => (++k >= 5 ? done() : "
                         "requestAnimationFrame(f)); requestAnimationFrame(f); })")  # 5 animation frames drawn
    assert viewer.remote_requests == []


def test_set_frame_changes_frame_text(tmp_path, open_viewer):
    viewer = open_viewer(write_viewer_page([("a", FIVE_JOINT_BVH, [1, 3])], tmp_path / "frames.html"))
    _assert_loaded(viewer)
    assert viewer.set_frame(3) == 3
    assert viewer.frame_text().startswith("Frame 3 / 4")
    assert "frame 3 / 4" in viewer.page.inner_text(".clip-label")
    assert viewer.page.is_visible(".clip-label .key"), "frame 3 is a highlighted key pose"
    assert viewer.set_frame(2) == 2
    assert viewer.frame_text().startswith("Frame 2 / 4")
    assert not viewer.page.is_visible(".clip-label .key")
    assert viewer.set_frame(99) == 4  # clamped to the last frame
    assert viewer.page.locator("#markers .marker").count() == 2
    assert viewer.page.inner_text("#play") == "Play"  # setFrame pauses playback


def test_play_advances_frames(tmp_path, open_viewer):
    viewer = open_viewer(write_viewer_page([("a", THREE_JOINT_BVH)], tmp_path / "play.html"))
    _assert_loaded(viewer)
    viewer.set_frame(0)
    viewer.page.click("#play")
    assert viewer.page.inner_text("#play") == "Pause"
    viewer.page.wait_for_function(
        "() => !document.getElementById('frame-text').textContent.startsWith('Frame 0 ')", timeout=10_000
    )
    viewer.page.click("#play")
    assert viewer.page.inner_text("#play") == "Play"


def test_broken_bvh_reports_error(tmp_path, open_viewer):
    truncated = FIVE_JOINT_BVH.replace("Frames: 5", "Frames: 9")  # promises rows that are not there
    viewer = open_viewer(write_viewer_page([("broken", truncated)], tmp_path / "broken.html"))
    state = viewer.state()
    assert state["ready"] is False
    assert state["error"] and "broken" in state["error"]
    assert viewer.dataset()["error"] == state["error"]
    assert viewer.page.is_visible("#error")


def test_project_bvh_writer_round_trip(tmp_path, open_viewer):
    from dcmm.io import bvh
    motion = bvh.parse_bvh(FIVE_JOINT_BVH)
    path = tmp_path / "written.bvh"
    bvh.write_bvh(path, motion)
    viewer = open_viewer(write_viewer_page_from_files([path], tmp_path / "written.html"))
    state = _assert_loaded(viewer)
    assert [(c["name"], c["bones"], c["frames"]) for c in state["clips"]] == [("written", 8, 5)]


# ---------------------------------------------------------------- page-writing tests (no browser)

def test_page_is_self_contained_and_written_atomically(tmp_path):
    out = write_viewer_page([("a</script><b>", FIVE_JOINT_BVH, [0, 4])], tmp_path / "sub" / "v.html", title="<T&>")
    text = out.read_text(encoding="utf-8")
    assert text.count("</script>") == text.count("<script")  # the clip name cannot close a script
    assert "<title>&lt;T&amp;&gt;</title>" in text
    assert "data:text/javascript;base64," in text
    assert sorted(p.name for p in out.parent.iterdir()) == ["v.html"]  # no temp file left behind
    if os.name == "posix":
        assert out.stat().st_mode & 0o044 == 0o044, "page should be readable by others, not 0600"
    payload = re.search(r'<script type="application/json" id="dcmm-clips">(.*?)</script>', text, re.S).group(1)
    (clip,) = json.loads(payload)
    assert clip == {"name": "a</script><b>", "bvh": FIVE_JOINT_BVH, "highlights": [0, 4]}


def test_from_files_names_clips_by_stem(tmp_path):
    paths = []
    for name, text in [("left", FIVE_JOINT_BVH), ("right", THREE_JOINT_BVH)]:
        paths.append(tmp_path / f"{name}.bvh")
        paths[-1].write_text(text, encoding="utf-8")
    text = write_viewer_page_from_files(paths, tmp_path / "files.html").read_text(encoding="utf-8")
    payload = re.search(r'id="dcmm-clips">(.*?)</script>', text, re.S).group(1)
    assert [c["name"] for c in json.loads(payload)] == ["left", "right"]


@pytest.mark.parametrize(
    "clips, error",
    [
        ([], ValueError),
        ([("x", "not a bvh")], ValueError),
        ([("x", FIVE_JOINT_BVH, [5])], ValueError),  # highlight past the last frame
        ([("x",)], ValueError),
        ([(1, FIVE_JOINT_BVH)], TypeError),
    ],
)
def test_invalid_clips_are_rejected(tmp_path, clips, error):
    with pytest.raises(error):
        write_viewer_page(clips, tmp_path / "bad.html")
    assert not (tmp_path / "bad.html").exists()


def _odd_layout(text: str) -> str:
    """FIVE_JOINT_BVH as other writers lay it out: braces on the joint's line, keywords in lowercase,
    a blank line after MOTION, ``Frames:5`` without a space: all read by dcmm, some not by three.js."""
    text = re.sub(r"\n\s*\{", " {", text)
    for word in ("OFFSET", "CHANNELS", "JOINT", "End Site"):
        text = text.replace(word, word.lower())
    return text.replace("MOTION\n", "MOTION\n\n").replace("Frames: ", "Frames:")


def test_a_file_in_any_layout_the_reader_takes_plays(tmp_path, open_viewer):
    path = tmp_path / "odd.bvh"
    path.write_text(_odd_layout(FIVE_JOINT_BVH), encoding="utf-8")
    viewer = open_viewer(write_viewer_page_from_files([path], tmp_path / "odd.html"))
    state = _assert_loaded(viewer)
    assert [(c["name"], c["bones"], c["frames"]) for c in state["clips"]] == [("odd", 8, 5)]


def test_from_files_embeds_the_file_as_the_writer_writes_it(tmp_path):
    from dcmm.io.bvh import BVHError, format_bvh, parse_bvh

    odd = tmp_path / "odd.bvh"
    odd.write_text(_odd_layout(FIVE_JOINT_BVH), encoding="utf-8")
    text = write_viewer_page_from_files([odd], tmp_path / "odd.html").read_text(encoding="utf-8")
    (clip,) = json.loads(re.search(r'id="dcmm-clips">(.*?)</script>', text, re.S).group(1))
    assert clip["bvh"] == format_bvh(parse_bvh(FIVE_JOINT_BVH))
    two = tmp_path / "two.bvh"
    head, motion = FIVE_JOINT_BVH.split("MOTION")
    second = "ROOT Other\n{\n  OFFSET 0 0 0\n  CHANNELS 0\n}\n"
    two.write_text(head + second + "MOTION" + motion, encoding="utf-8")
    with pytest.raises(BVHError, match=r"two\.bvh: 2 ROOT hierarchies \(Hips, Other\)"):
        write_viewer_page_from_files([two], tmp_path / "two.html")
    assert not (tmp_path / "two.html").exists()


def test_frames_pattern_stays_on_its_line():
    """The declared frame count is read from its own line only (a pattern spanning newlines took
    quadratic time on a file of many blank lines)."""
    from dcmm.viewer import _declared_frames

    assert _declared_frames("HIERARCHY\n\n\n  frames:\t12\nFrame Time: 0.1\n") == 12
    assert _declared_frames("HIERARCHY\nFrames:\n5\n") is None
    assert _declared_frames("HIERARCHY\n" + "\n" * 50_000 + "x") is None
