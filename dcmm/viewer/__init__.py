"""Self-contained HTML viewer for BVH clips.

:func:`write_viewer_page` writes ONE HTML file that plays one or several BVH
clips side by side in the browser with three.js and its ``BVHLoader``.  The
page needs no network at view time: three.js (vendored in ``vendor/``, see
``scripts/vendor_three.sh``) is inlined through an import map whose entries
are base64 ``data:`` URLs, and each BVH text is embedded as a JSON string and
parsed in the page with ``BVHLoader.parse``.

The page reports what it loaded for tests and tooling::

    window.dcmmViewer = {ready, clips: [{name, bones, joints, frames, frameTime}],
                         error, setFrame(i), play(), pause()}

and mirrors ``{ready, clips, error}`` as JSON in ``document.body.dataset.viewer``.
``bones`` counts every bone BVHLoader built (joints *and* End Sites);
``joints`` excludes End Sites.
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
from collections.abc import Iterable, Sequence
from importlib import resources
from pathlib import Path
from typing import Union

from dcmm.io.files import atomic_write_text

__all__ = ["render_viewer_html", "write_viewer_page", "write_viewer_page_from_files"]

#: ``(name, bvh_text)`` or ``(name, bvh_text, highlighted_frame_indices)``.
Clip = Union[tuple[str, str], tuple[str, str, Sequence[int]]]

# import-map specifier -> vendored file
_MODULES = {
    "three": "three.module.min.js",
    "three/addons/loaders/BVHLoader.js": "BVHLoader.js",
    "three/addons/controls/OrbitControls.js": "OrbitControls.js",
}
_PLACEHOLDERS = ("__DCMM_TITLE__", "__DCMM_IMPORTMAP__", "__DCMM_CLIPS__")
# [ \t], not \s: \s also matches newlines, which made a file of many blank lines cost quadratic time.
_FRAMES_RE = re.compile(r"^[ \t]*Frames[ \t]*:[ \t]*(\d+)", re.MULTILINE | re.IGNORECASE)


def _package_file(*parts: str) -> str:
    return resources.files(__name__).joinpath(*parts).read_text(encoding="utf-8")


def _data_url(js_source: str) -> str:
    encoded = base64.b64encode(js_source.encode("utf-8")).decode("ascii")
    return f"data:text/javascript;base64,{encoded}"


def _import_map() -> str:
    imports = {spec: _data_url(_package_file("vendor", name)) for spec, name in _MODULES.items()}
    return json.dumps({"imports": imports}, indent=1)


def _json_for_script(value: object) -> str:
    """JSON safe to place inside ``<script type="application/json">``."""
    text = json.dumps(value, ensure_ascii=False)
    # '<' only occurs inside JSON strings, where \u003c is an equivalent escape;
    # this rules out a premature "</script>" or "<!--".
    return text.replace("<", "\\u003c")


def _declared_frames(bvh_text: str) -> int | None:
    match = _FRAMES_RE.search(bvh_text)
    return int(match.group(1)) if match else None


def _normalise_clip(index: int, clip: Clip) -> dict:
    if not 2 <= len(clip) <= 3:
        raise ValueError(f"clip {index}: expected (name, bvh_text[, highlights]), got {len(clip)} items")
    name, bvh_text = clip[0], clip[1]
    if not isinstance(name, str) or not isinstance(bvh_text, str):
        raise TypeError(f"clip {index}: name and bvh_text must be str")
    if "HIERARCHY" not in bvh_text or "MOTION" not in bvh_text:
        raise ValueError(f"clip {index} ({name!r}): text is not BVH (no HIERARCHY/MOTION section)")
    highlights = sorted({int(k) for k in clip[2]}) if len(clip) == 3 else []
    frames = _declared_frames(bvh_text)
    bad = [k for k in highlights if k < 0 or (frames is not None and k >= frames)]
    if bad:
        last = "" if frames is None else f"..{frames - 1}"
        raise ValueError(f"clip {index} ({name!r}): highlighted frames {bad} outside 0{last}")
    return {"name": name, "bvh": bvh_text, "highlights": highlights}


def render_viewer_html(clips: Sequence[Clip], title: str = "DCMM") -> str:
    """Return the viewer page for ``clips`` as an HTML string (see module docstring)."""
    if len(clips) == 0:
        raise ValueError("write_viewer_page needs at least one clip")
    specs = [_normalise_clip(i, clip) for i, clip in enumerate(clips)]
    page = _package_file("template.html")
    values = {
        "__DCMM_TITLE__": html.escape(title),
        "__DCMM_IMPORTMAP__": _import_map(),
        "__DCMM_CLIPS__": _json_for_script(specs),
    }
    for placeholder in _PLACEHOLDERS:
        if page.count(placeholder) != 1:
            raise RuntimeError(f"viewer template must contain {placeholder} exactly once")
    # Substitute in one pass so placeholder-like text inside a BVH is left alone.
    pattern = re.compile("|".join(re.escape(p) for p in _PLACEHOLDERS))
    return pattern.sub(lambda m: values[m.group(0)], page)


def write_viewer_page(clips: Sequence[Clip], out_path: str | os.PathLike, title: str = "DCMM") -> Path:
    """Write a self-contained HTML page playing ``clips`` side by side.

    ``clips`` is a list of ``(name, bvh_text)`` pairs, optionally with a third
    element: frame indices to highlight (e.g. key poses), shown as markers on
    the frame slider and in the clip's label.  The file is written atomically
    (temporary file in the same folder, then ``os.replace``).  Returns the path.
    """
    path = Path(out_path)
    page = render_viewer_html(clips, title=title)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, page)
    return path


def write_viewer_page_from_files(
    paths: Iterable[str | os.PathLike], out_path: str | os.PathLike, title: str = "DCMM"
) -> Path:
    """Like :func:`write_viewer_page`, reading BVH files; each clip is named by its file stem.

    Every file is parsed first (:func:`dcmm.io.bvh.read_bvh`): a file that is not a sound BVH raises
    a BVHError naming it, its line and the problem, and no page is written. The page holds each file as
    the writer writes it (one statement a line, canonical keywords), so every layout the reader takes
    (``ROOT Hips {`` on one line, lowercase keywords, blank lines) plays in three.js's stricter loader."""
    from dcmm.io.bvh import BVHError, format_bvh, read_bvh

    clips = []
    for p in paths:
        motion = read_bvh(p)
        if motion.num_frames == 0:
            raise BVHError(str(p), None, "the file has no frames to show")
        roots = [motion.skeleton.names[j] for j, q in enumerate(motion.skeleton.parents) if q < 0]
        if len(roots) > 1:
            raise BVHError(str(p), None, f"{len(roots)} ROOT hierarchies ({', '.join(roots[:4])}); the viewer "
                                         "plays one skeleton a clip")
        clips.append((Path(p).stem, format_bvh(motion)))
    return write_viewer_page(clips, out_path, title=title)
