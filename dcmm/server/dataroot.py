"""The data root: a folder (BVH files and .zip archives inside it) or one .zip, listed and read in place.

``dcmm serve --data FOLDER_OR_ZIP`` lets the editor open clips from it (``/api/data/*``). Nothing
outside it is ever listed or read: absolute paths, drive letters, NUL bytes, ``~`` and ``..``
components are refused with 403, symlinks that resolve outside the root are neither listed nor
opened, and archive members with unsafe names are not listed. A clip is named by its path relative
to the root; a member of an archive inside a folder root by ``archive.zip::member``.
"""
from __future__ import annotations

import os
import re
import threading
import time
import zipfile
import zlib
from pathlib import Path

from fastapi import HTTPException

from dcmm.server.limits import MAX_DATA_FILE_BYTES


class DataRoot:
    """The clips under ``root`` (a folder or one .zip), each at most ``max_file_bytes``; the listing
    is cached for 30 seconds."""

    def __init__(self, root: str | os.PathLike, max_file_bytes: int = MAX_DATA_FILE_BYTES):
        self.path = Path(root).expanduser().resolve()
        if not self.path.exists():
            raise FileNotFoundError(f"data root not found: {root}")
        self.is_zip = self.path.is_file()
        if self.is_zip and not zipfile.is_zipfile(self.path):
            raise ValueError(f"data root {root} is a file but not a .zip archive")
        self.max_file_bytes = max_file_bytes
        self._cache: tuple[float, list[tuple[str, int]]] | None = None
        self._lock = threading.Lock()

    def entries(self) -> list[tuple[str, int]]:
        """``(path, size)`` of every BVH, sorted; ``archive.zip::member`` for zip members in a folder."""
        with self._lock:
            if self._cache and time.monotonic() - self._cache[0] < 30.0:
                return self._cache[1]
            if self.is_zip:
                out = self._zip_entries(self.path, "")
            else:
                out = []
                for dirpath, dirnames, filenames in os.walk(self.path):  # symlinked folders are not followed
                    dirnames.sort()
                    for name in sorted(filenames):
                        p = Path(dirpath) / name
                        rel = p.relative_to(self.path).as_posix()
                        low = name.lower()
                        if low.endswith(".bvh") and p.is_file() and self._inside(p):
                            out.append((rel, p.stat().st_size))
                        elif low.endswith(".zip") and p.is_file() and self._inside(p) and zipfile.is_zipfile(p):
                            out += self._zip_entries(p, rel + "::")
            self._cache = (time.monotonic(), out)
            return out

    @staticmethod
    def _zip_entries(archive: Path, prefix: str) -> list[tuple[str, int]]:
        with zipfile.ZipFile(archive) as zf:
            return sorted((prefix + i.filename, i.file_size) for i in zf.infolist()
                          if i.filename.lower().endswith(".bvh") and not i.is_dir() and _safe_rel(i.filename))

    def _inside(self, p: Path) -> bool:
        try:
            return p.resolve().is_relative_to(self.path)
        except OSError:
            return False

    def read(self, rel: str) -> str:
        """The text of the BVH at ``rel``; 403 for a path outside the root, 404 if there is none."""
        outer, sep, member = rel.partition("::")
        if self.is_zip:
            if sep:
                raise HTTPException(403, f"{rel!r}: the data root is one archive; name its members directly")
            outer, member = "", rel
        _check_rel(outer or member, rel)
        if member:
            _check_rel(member, rel)
        if not (member or outer).lower().endswith(".bvh"):
            raise HTTPException(403, f"{rel!r}: only .bvh files can be opened from the data root")
        if self.is_zip or sep:
            archive = self.path if self.is_zip else self._resolve(outer, rel)
            if not archive.is_file() or not zipfile.is_zipfile(archive):
                raise HTTPException(404, f"{rel!r}: no such archive in the data root")
            with zipfile.ZipFile(archive) as zf:
                try:
                    info = zf.getinfo(member)
                except KeyError:
                    raise HTTPException(404, f"{rel!r}: no such clip in the data root") from None
                self._check_size(rel, info.file_size)
                try:
                    data = zf.read(info)
                except (zipfile.BadZipFile, zlib.error, EOFError) as e:  # bad CRC, truncated or corrupt member
                    raise HTTPException(422, f"{rel!r}: the archive member cannot be read ({e})") from None
        else:
            p = self._resolve(outer, rel)
            if not p.is_file():
                raise HTTPException(404, f"{rel!r}: no such clip in the data root")
            self._check_size(rel, p.stat().st_size)
            data = p.read_bytes()
        return decode_text(data, rel)

    def _resolve(self, rel: str, shown: str) -> Path:
        p = (self.path / rel).resolve()
        if not p.is_relative_to(self.path):
            raise HTTPException(403, f"{shown!r} resolves outside the data root")
        return p

    def _check_size(self, rel: str, size: int) -> None:
        if size > self.max_file_bytes:
            raise HTTPException(413, f"{rel!r} is {size} bytes; clips larger than {self.max_file_bytes} "
                                     "bytes are not opened")


_DRIVE_RE = re.compile(r"^[A-Za-z]:")


def _safe_rel(rel: str) -> bool:
    if not rel or "\x00" in rel or rel.startswith(("/", "\\")) or _DRIVE_RE.match(rel):
        return False
    return ".." not in re.split(r"[\\/]+", rel)


def _check_rel(rel: str, shown: str) -> None:
    """403 for absolute paths, drive letters, NUL bytes and any '..' component."""
    if not rel or "\x00" in rel:
        raise HTTPException(403, f"{shown!r} is not a valid data path")
    if rel.startswith(("/", "\\")) or _DRIVE_RE.match(rel) or rel.startswith("~"):
        raise HTTPException(403, f"{shown!r}: absolute paths are not allowed; give a path relative to the "
                                 "data root")
    if ".." in re.split(r"[\\/]+", rel):
        raise HTTPException(403, f"{shown!r}: '..' is not allowed; paths must stay inside the data root")


def decode_text(data: bytes, name: str) -> str:
    """The UTF-8 text of a file (a BOM is dropped); 422 naming the file and the first bad byte."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise HTTPException(422, f"{name}: not a UTF-8 text file ({e.reason} at byte {e.start})") from None
