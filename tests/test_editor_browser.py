"""The editor page end to end in headless Chromium against a real server on loopback.

Upload a BVH, mark two keys, run a (small) key-pose search, watch the result play, drag the
interpolation slider between two results, build a transition and a timeline, download a BVH and
parse it. Every request the page makes must go to the test server (three.js is served from the
vendored files). A key-pose result's keys stand as ghosts beside it, checked joint by joint against
the source clip. Screenshots go to the test's tmp folder; with ``DCMM_UPDATE_DOCS=1`` the final ones
also replace ``docs/editor.png`` and ``docs/editor_ghosts.png``.

Needs ``/usr/bin/chromium`` (Debian package) and Playwright for Python; its own browser downloads
are never used. Skipped with a reason when either is missing.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.livesrv import live_server

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TIMEOUT_MS = 90_000
DOCS_PNG = Path(__file__).resolve().parents[1] / "docs" / "editor.png"
GHOSTS_PNG = DOCS_PNG.with_name("editor_ghosts.png")

if not os.path.exists(CHROMIUM):
    pytest.skip(f"{CHROMIUM} not found: browser tests need the Debian chromium package", allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright for Python is not installed")




MASTER = "master-token-of-the-test-server"  # what `dcmm serve` prints in the editor's URL as #token=


@pytest.fixture(scope="module")
def model():
    from dcmm.modelfile import load_model

    return load_model(None)


@pytest.fixture(scope="module")
def server(model):
    from dcmm.modelfile import DEFAULT_MODEL
    from dcmm.server.app import create_app

    with live_server(create_app(DEFAULT_MODEL, model=model, token=MASTER)) as url:
        yield url


@pytest.fixture
def upload_file(model, tmp_path):
    """A BVH with the model's skeleton: a sampled clip written at 30 fps by write_motion."""
    from dcmm.generate import generate, sample_latents, write_motion

    x = generate(model.net, sample_latents(1, model.latent_dim, 7))[0]
    path = tmp_path / "walk_sample.bvh"
    write_motion(path, model.spec, x, fps=30)
    return path


@pytest.fixture
def page(server):
    yield from _open_editor(server, f"{server}/#token={MASTER}")


def _open_editor(server: str, url: str):
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        context = browser.new_context(viewport={"width": 1440, "height": 900}, accept_downloads=True)
        pg = context.new_page()
        pg.set_default_timeout(TIMEOUT_MS)
        pg.remote_requests = []
        pg.console_errors = []

        def route(r):
            if r.request.url.startswith((server, "data:", "blob:")):
                r.continue_()
            else:
                pg.remote_requests.append(r.request.url)
                r.abort()

        pg.route("**/*", route)
        pg.on("console", lambda m: pg.console_errors.append(m.text) if m.type == "error" else None)
        pg.on("pageerror", lambda e: pg.console_errors.append(str(e)))
        pg.goto(url)
        pg.wait_for_function("window.dcmmEditor.ready === true || window.dcmmEditor.lastError !== null")
        yield pg
        context.close()
        browser.close()


def state(page, expr: str):
    return page.evaluate(f"window.dcmmEditor.{expr}")


def wait_for(page, js: str):
    """Wait until ``js`` (over ``ed = window.dcmmEditor``) is true; fail early on a page error."""
    page.wait_for_function(f"(() => {{ const ed = window.dcmmEditor; if (ed.lastError) return true; return {js}; }})()")
    assert state(page, "lastError") is None, state(page, "lastError")


def animation_frames(page, n: int) -> None:
    """Return after the page has drawn ``n`` more animation frames (a condition, not a fixed sleep)."""
    page.evaluate("(n) => new Promise((done) => { let k = 0; const f = () => (++k >= n ? done() : "
                  "requestAnimationFrame(f)); requestAnimationFrame(f); })", n)


def test_editor_end_to_end(page, server, upload_file, tmp_path):
    from dcmm.io.bvh import parse_bvh

    assert state(page, "ready") is True and state(page, "lastError") is None
    assert "latent 50" in page.text_content("#model-facts")

    # open: upload a BVH
    page.set_input_files("#upload", str(upload_file))
    wait_for(page, "ed.current !== null && ed.current.kind === 'clip'")
    frames = state(page, "current.frames")
    assert frames == 88 or 85 <= frames <= 90  # 30 frames at 10 fps, written at 30 fps
    assert page.locator("#results li").count() == 1

    # scrub with the slider and mark two key poses
    page.locator("#frame-slider").fill("15")
    assert state(page, "frame") == 15
    page.click("#mark-key")
    page.locator("#frame-slider").fill("60")
    assert state(page, "frame") == 60 and "60" in page.text_content("#frame-counter")
    page.click("#mark-key")
    assert page.locator("#keys li").count() == 2
    assert [k["frame"] for k in state(page, "keys")] == [15, 60]
    assert page.locator("#markers .marker.mark").count() == 2
    page.screenshot(path=str(tmp_path / "1-keys.png"))

    # search with live progress
    page.fill("#max-iter", "25")
    assert not page.is_checked("#any-order")  # the keys land in the order marked (the default)
    page.click("#run-search")
    wait_for(page, "ed.job !== null")
    wait_for(page, "ed.job.status === 'done' && ed.current.kind === 'keypose'")
    assert "done" in page.text_content("#job-text") and "iteration 50 / 50" in page.text_content("#job-text")  # 25 on z + 25 on the detail code
    key_frames = state(page, "current.keyFrames")
    assert len(key_frames) == 2 and state(page, "current.frames") == 30
    assert key_frames[0] < key_frames[1]
    assert page.locator("#markers .marker.key").count() == len(set(key_frames))

    # the result plays: the frame counter advances
    assert state(page, "playing") is True
    before, text_before = state(page, "advanced"), page.text_content("#frame-counter")
    wait_for(page, f"ed.advanced > {before + 3}")  # however long the machine takes to draw them
    assert page.text_content("#frame-counter") != text_before
    page.screenshot(path=str(tmp_path / "2-result.png"))

    # a key frame of the result is highlighted
    page.evaluate(f"window.dcmmEditor.setFrame({key_frames[0]})")
    assert page.is_visible("#key-badge") and page.text_content("#key-badge") == "KEY POSE"

    # two more results (samples), then the interpolation slider between two of them
    page.fill("#sample-n", "2")
    page.click("#sample")
    wait_for(page, "ed.results.filter((r) => r.has_latent).length >= 3")
    results = state(page, "results")
    keypose_id = next(r["id"] for r in results if r["kind"] == "keypose")
    sample_ids = [r["id"] for r in results if r["kind"] == "sample"]
    page.select_option("#interp-a", keypose_id)
    page.select_option("#interp-b", sample_ids[0])
    page.locator("#interp-t").fill("0.5")
    wait_for(page, "ed.interp.requests >= 1 && ed.interp.shownT === 0.5 && ed.current.kind === 'interpolate'")
    first = state(page, "interp.resultId")
    page.locator("#interp-t").fill("0.8")
    wait_for(page, "ed.interp.shownT === 0.8")
    assert state(page, "interp.resultId") != first and page.text_content("#interp-value") == "0.80"
    page.screenshot(path=str(tmp_path / "3-interpolate.png"))
    page.click("#interp-keep")
    wait_for(page, "ed.results.some((r) => r.kind === 'interpolate')")

    # a transition A -> B and a timeline of two results
    page.click("#transition")
    wait_for(page, "ed.current.kind === 'transition'")
    page.click(f"#results li[data-id='{keypose_id}'] .add-timeline")
    page.click(f"#results li[data-id='{sample_ids[1]}'] .add-timeline")
    assert page.locator("#timeline li").count() == 2
    page.check("#timeline-hold")
    page.click("#compose")
    wait_for(page, "ed.current.kind === 'compose'")
    assert state(page, "current.frames") > 60

    # download the key-pose result at 30 fps and parse it
    page.click(f"#results li[data-id='{keypose_id}']")
    wait_for(page, f"ed.current.id === '{keypose_id}'")
    page.select_option("#export-fps", "30")
    with page.expect_download() as dl:
        page.click("#download")
    path = tmp_path / "download.bvh"
    dl.value.save_as(path)
    motion = parse_bvh(path.read_text(), str(path))
    assert abs(motion.fps - 30) < 1e-6 and 85 <= motion.num_frames <= 90

    # final state for the docs: the result paused on its first key pose
    page.evaluate(f"window.dcmmEditor.setFrame({key_frames[0]})")
    animation_frames(page, 5)
    shot = tmp_path / "editor.png"
    page.screenshot(path=str(shot))
    if os.environ.get("DCMM_UPDATE_DOCS") == "1":
        DOCS_PNG.parent.mkdir(exist_ok=True)
        shutil.copyfile(shot, DOCS_PNG)

    assert state(page, "lastError") is None
    assert page.remote_requests == [], page.remote_requests
    assert page.console_errors == [], page.console_errors


def test_editor_shows_api_errors(page, tmp_path):
    """A bad upload shows the server's message (and the page stays usable)."""
    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n")
    page.set_input_files("#upload", str(bad))
    page.wait_for_function("window.dcmmEditor.lastError !== null")
    msg = state(page, "lastError")
    assert msg.startswith("422") and "broken.bvh" in msg
    assert page.is_visible("#error") and "broken.bvh" in page.text_content("#error-text")
    page.click("#error-close")
    assert not page.is_visible("#error")
    page.click("#sample")
    page.wait_for_function("window.dcmmEditor.current !== null && window.dcmmEditor.current.kind === 'sample'")


def test_editor_ghosts_show_each_key_beside_the_result(page, upload_file, tmp_path):
    """A key-pose result shows each key as a ghost beside the figure, within a frame of where the key
    landed: the source clip's pose at the key frame, turned to the figure's heading (and, the warp
    being exact, the figure's own pose there), labelled with the server's warp report."""
    from dcmm.io.bvh import parse_bvh
    from dcmm.kinematics import forward_kinematics, motion_to_local

    page.set_input_files("#upload", str(upload_file))
    wait_for(page, "ed.current !== null && ed.current.kind === 'clip'")
    clip_id = state(page, "current.id")
    source_frames, pinned = [10, 45, 80], {0: 4, 2: 24}  # the first and last key pinned far apart
    for f in source_frames:
        page.evaluate(f"window.dcmmEditor.setFrame({f})")
        page.click("#mark-key")
    for i, target in pinned.items():
        page.fill(f"#keys li:nth-child({i + 1}) input[type=number]", str(target))
        page.dispatch_event(f"#keys li:nth-child({i + 1}) input[type=number]", "change")
    page.fill("#max-iter", "10")
    page.click("#run-search")
    wait_for(page, "ed.job !== null && ed.job.status === 'done' && ed.current.kind === 'keypose'")
    wait_for(page, "ed.ghosts.length === 3 && ed.ghosts.every((g) => g.offset !== undefined)")
    result_id = state(page, "current.id")
    res = next(r for r in state(page, "results") if r["id"] == result_id)  # as GET /api/results/{id} gave it
    meta = res["meta"]
    assert meta["key_sources"] == [{"clip_id": clip_id, "frame": f} for f in source_frames]
    landed = res["key_frames"]
    assert landed[0] == 4 and landed[2] == 24
    ghosts = state(page, "ghosts")
    assert [g["frame"] for g in ghosts] == landed and not any(g["missing"] for g in ghosts)

    # the playhead on the first key's frame: its ghost shows, the last key's (20 frames on) does not
    page.evaluate(f"window.dcmmEditor.setFrame({landed[0]})")
    ghosts = state(page, "ghosts")
    assert ghosts[0]["visible"] and not ghosts[2]["visible"]
    assert ghosts[1]["visible"] == (abs(landed[1] - landed[0]) <= 1)
    assert page.is_visible("#ghost-legend li[data-key='0'].on") and not page.is_visible("#ghost-legend li[data-key='2'].on")
    page.evaluate(f"window.dcmmEditor.setFrame({landed[0] + 2})")  # two frames off: hidden again
    assert not state(page, "ghosts[0].visible")
    page.evaluate(f"window.dcmmEditor.setFrame({landed[2] - 1})")  # within a frame of the last key
    assert state(page, "ghosts[2].visible") and not state(page, "ghosts[0].visible")

    # the warp size shown is the server's report, per key
    legend = [page.text_content(f"#ghost-legend li[data-key='{i}']") for i in range(3)]
    for i, w in enumerate(meta["warp"]["keys"]):
        assert ghosts[i]["warp_deg"] == w["max_offset_deg"]
        assert f"warp {w['max_offset_deg']:.1f}\u00b0" in legend[i]
        assert f"error {w['error_before_deg']:.1f}\u00b0 \u2192 {w['error_after_deg']:.1f}\u00b0" in legend[i]
    assert any(w["max_offset_deg"] > 0.1 for w in meta["warp"]["keys"])  # a real warp, not an empty report

    # each ghost's joints: the source clip's pose at the key frame, turned about Y and set beside the
    # figure; and, since the warp makes each key hold, the figure's own pose at the landed frame
    src = parse_bvh(upload_file.read_text(), str(upload_file))
    names = src.skeleton.names
    lrot, lpos = motion_to_local(src)
    _, gpos = forward_kinematics(src.skeleton.parents, lrot, lpos)  # (T, J, 3)
    root = state(page, "skeleton.root")
    height = float(np.ptp(gpos[0, :, 1]))
    for i, g in enumerate(ghosts):
        page.evaluate(f"window.dcmmEditor.setFrame({g['frame']})")
        shown = page.evaluate(f"window.dcmmEditor.ghostJoints({i})")
        figure = page.evaluate("window.dcmmEditor.figureJoints()")
        joints = [n for n in names if n in shown and n != names[0]]
        assert len(joints) == len(names) - 1  # every body joint (the reference root is no body part)
        ghost = np.array([shown[n] for n in joints])
        pose = gpos[source_frames[i], [names.index(n) for n in joints]]
        a = np.radians(g["yaw_deg"])
        turn = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # R_y(a)
        r = joints.index(root)
        np.testing.assert_allclose(ghost - ghost[r], (pose - pose[r]) @ turn.T, atol=1e-4 * height)
        assert abs(ghost[r, 1] - pose[r, 1]) < 1e-4 * height  # the source's height
        offset = np.array(g["offset"])
        assert offset[1] == 0 and np.linalg.norm(offset) > 0.5 * height  # beside the figure, not in it
        np.testing.assert_allclose(ghost - offset, np.array([figure[n] for n in joints]), atol=2e-3 * height)

    # another item shows no ghosts; the result shown again draws them from its summary
    page.click(f"#results li[data-id='{clip_id}']")
    wait_for(page, f"ed.current.id === '{clip_id}'")
    assert state(page, "ghosts") == [] and not page.is_visible("#ghost-legend") and page.locator(".ghost-tag").count() == 0
    page.click(f"#results li[data-id='{result_id}']")
    wait_for(page, f"ed.current.id === '{result_id}' && ed.ghosts.length === 3")
    page.evaluate(f"window.dcmmEditor.setFrame({landed[0]})")
    assert [g["visible"] for g in state(page, "ghosts")][::2] == [True, False]
    animation_frames(page, 5)
    assert page.is_visible(".ghost-tag") and page.locator(".ghost-tag:visible").count() == sum(
        g["visible"] for g in state(page, "ghosts"))
    shot = tmp_path / "ghosts.png"
    page.locator("#viewport").screenshot(path=str(shot))
    if os.environ.get("DCMM_UPDATE_DOCS") == "1":
        shutil.copyfile(shot, GHOSTS_PNG)
    assert page.remote_requests == [] and page.console_errors == [], (page.remote_requests, page.console_errors)


def test_a_reload_keeps_the_session_and_its_results(page):
    """The page keeps its session token for the tab (sessionStorage): a reload shows the same results."""
    page.click("#sample")
    page.wait_for_function("window.dcmmEditor.current !== null && window.dcmmEditor.current.kind === 'sample'")
    before = [r["id"] for r in state(page, "results")]
    page.reload()
    page.wait_for_function("window.dcmmEditor.ready === true || window.dcmmEditor.lastError !== null")
    assert state(page, "lastError") is None
    assert [r["id"] for r in state(page, "results")] == before and before
    assert page.console_errors == [], page.console_errors


def test_without_the_printed_url_the_page_says_how_to_open_it(server):
    """No #token= (another user of the machine who found the port, or a bookmark): no session, and the
    page says to open the URL `dcmm serve` printed."""
    for pg in _open_editor(server, f"{server}/"):
        msg = state(pg, "lastError")
        assert state(pg, "ready") is not True and msg and "URL `dcmm serve` printed" in msg, msg
