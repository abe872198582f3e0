"""The Blender add-on (``dcmm_blender/``, Blender 4.2-4.5) and the zip that installs it.

The add-on runs inside Blender with only Python's standard library and Blender's own modules: it
talks to ``dcmm serve`` over loopback HTTP with the client token (``X-DCMM-Token``), so Blender needs
no PyTorch. :func:`write_addon_zip` packs it as a legacy add-on (one package folder with ``bl_info``)
for Preferences > Add-ons > Install from Disk.
"""
from __future__ import annotations

import os
import zipfile
from pathlib import Path

ADDON_DIR = Path(__file__).parent / "dcmm_blender"
PACKAGE = "dcmm_blender"


def addon_files() -> list[Path]:
    """The add-on's source files, sorted (the zip is the same for the same sources)."""
    return sorted(p for p in ADDON_DIR.glob("*.py") if p.is_file())


def write_addon_zip(out: str | os.PathLike) -> Path:
    """Write the installable add-on zip (``dcmm_blender/__init__.py`` ...) to ``out``."""
    out = Path(out)
    if out.suffix.lower() != ".zip":
        raise ValueError(f"--out {out}: the add-on is installed from a .zip file; name one ending in .zip")
    out.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in addon_files():
            info = zipfile.ZipInfo(f"{PACKAGE}/{p.name}", date_time=(2024, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, p.read_bytes(), zipfile.ZIP_DEFLATED)
    return out
