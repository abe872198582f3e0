"""Atomic file writes, the check that a command's outputs spare its inputs, and motion-file discovery
(folders, files, .zip members read in place)."""
from __future__ import annotations

import math
import os
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from dcmm.errors import InputError


@contextmanager
def atomic_path(path: str | os.PathLike, mode: int | None = None):
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    A crash or exception leaves any previous file at ``path`` untouched. ``mode``: the file's permissions
    (default: the ordinary ones, 0666 less the umask); a secret's 0600 holds from the file's creation on.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder; give the name of a file to write")
    blocking = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise NotADirectoryError(f"cannot write {path}: {blocking} is a file, not a folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        if mode is None:  # mkstemp makes 0600; give the file ordinary permissions
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str, mode: int | None = None) -> None:
    with atomic_path(path, mode) as tmp:
        tmp.write_text(text, encoding="utf-8")


def json_safe(value):
    """``value`` with every non-finite float replaced by None (JSON has no NaN or Infinity: jq and the
    browser's JSON.parse refuse Python's NaN token) and numpy scalars made Python numbers."""
    if getattr(value, "ndim", None) == 0 and hasattr(value, "item"):  # a numpy scalar
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


MAX_JSON_BYTES = 64 << 20  # a latent, pose or timeline file: kilobytes; more is not one of ours (or /dev/zero)


def read_small_text(path: str | os.PathLike, what: str, most: int | None = None) -> str:
    """The UTF-8 text of a small file, refused (InputError) past ``most`` bytes (default
    :data:`MAX_JSON_BYTES`): read at most that many, so a device or a huge file is not read into memory whole."""
    most = MAX_JSON_BYTES if most is None else most
    with open(path, "rb") as f:
        data = f.read(most + 1)
    if len(data) > most:
        raise InputError(f"{path}: larger than {most >> 20} MB; not a {what} file")
    return data.decode("utf-8")


def _file_key(path: str | os.PathLike) -> tuple:
    """What names one file: its device and inode where it exists (a symlink, a hard link or another letter
    case on a case-insensitive disk give the same), else its resolved path (relative spellings, '..')."""
    try:
        st = os.stat(path)
    except OSError:  # not there yet (an output): the spelling, resolved through any symlinked folders
        return ("path", str(Path(path).resolve()))
    return ("file", st.st_dev, st.st_ino)


def check_outputs(outputs: Mapping[str, str | os.PathLike],
                  inputs: Mapping[str, str | os.PathLike | None]) -> None:
    """Refuse, before any work, a command whose outputs would replace one of its inputs or one another.

    Writers replace their file without asking (:func:`atomic_path`), so an input named again as an
    output (``interpolate A B --out A``, ``keypose --key take.bvh:10 --out take.bvh``, or latent A as
    the ``X.latent.json`` written next to ``--out X.bvh``) would be lost without a word.
    ``outputs`` and ``inputs`` map what each file is (``"--out"``, ``"latent A"``) to its path; an
    input of None was not given.
    """
    written: dict[tuple, tuple[str, str | os.PathLike]] = {}
    for what, path in outputs.items():
        if Path(path).is_dir():  # refused here, before the first output is written, not when the last one is
            raise InputError(f"{what} ({path}) is a folder: choose another --out")
        key = _file_key(path)
        if key in written:
            raise InputError(f"{written[key][0]} and {what} are the same file ({path}): choose another --out")
        written[key] = (what, path)
    for name, path in inputs.items():
        hit = None if path is None else written.get(_file_key(path))
        if hit is not None:
            raise InputError(f"{hit[0]} ({hit[1]}) would overwrite {name} ({path}): choose another --out")


MAX_BVH_BYTES = 1 << 30  # ~7 hours of a 22-joint take at 30 fps; past it a file is not one take (or is /dev/zero)


def iter_bvh_sources(sources: list[str | os.PathLike]) -> Iterator[tuple[str, str]]:
    """Yield ``(name, text)`` for every BVH in ``sources`` (files, folders, or .zip archives).

    Folders are searched recursively; zip members are read without unpacking. Names are
    ``path`` for plain files and ``archive.zip::member`` for zip members (given so too, one member), sorted
    for determinism. A file named twice (a folder and a file in it) is read once.
    """
    seen: set[str] = set()
    for name, text in _iter_sources(sources):
        path, sep, member = name.partition("::")
        key = os.path.realpath(path) + sep + member  # ./a.bvh and a.bvh, a link to it: one file
        if key not in seen:
            seen.add(key)
            yield name, text


def _iter_sources(sources: list[str | os.PathLike]) -> Iterator[tuple[str, str]]:
    for src in sources:
        if "::" in str(src) and Path(str(src).split("::", 1)[0]).is_file():  # archive.zip::member, as keys take
            yield str(src), read_source_text(str(src))
            continue
        src = Path(src)
        if not src.exists():
            raise FileNotFoundError(f"motion source not found: {src}")
        if src.is_dir():
            for p in sorted(src.rglob("*")):
                if p.suffix.lower() == ".bvh" and p.is_file():
                    yield str(p), read_source_text(str(p))
                elif p.suffix.lower() == ".zip" and p.is_file():
                    yield from _iter_zip(p)
        elif src.suffix.lower() == ".zip":
            yield from _iter_zip(src)
        else:
            yield str(src), read_source_text(str(src))


def _iter_zip(archive: Path) -> Iterator[tuple[str, str]]:
    with zipfile.ZipFile(archive) as zf:
        for member in sorted(n for n in zf.namelist() if n.lower().endswith(".bvh")):
            yield f"{archive}::{member}", _decode(_read_member(zf, member, f"{archive}::{member}"))


def _too_large(name: str) -> InputError:
    return InputError(f"{name}: larger than {MAX_BVH_BYTES >> 20} MB; not a plausible BVH take (split it)")


def _read_member(zf: zipfile.ZipFile, member: str, name: str) -> bytes:
    # Refused before inflating; zipfile inflates no more than the archive declares (a lie fails its CRC).
    if zf.getinfo(member).file_size > MAX_BVH_BYTES:
        raise _too_large(name)
    return zf.read(member)


def _decode(data: bytes) -> str:
    # utf-8-sig: a UTF-8 byte-order mark (as some exporters write) is not part of the text
    return data.decode("utf-8-sig", errors="replace")


def read_source_text(name: str) -> str:
    """Read the text behind a name produced by :func:`iter_bvh_sources` (``a.zip::member`` too), refusing
    (InputError) more than :data:`MAX_BVH_BYTES`: at most that much is read, so a device is not read whole."""
    if "::" in name:
        archive, member = name.split("::", 1)
        with zipfile.ZipFile(archive) as zf:
            return _decode(_read_member(zf, member, name))
    with open(name, "rb") as f:
        data = f.read(MAX_BVH_BYTES + 1)
    if len(data) > MAX_BVH_BYTES:
        raise _too_large(name)
    return _decode(data)


def missing_motion(lines: list[str]) -> tuple[int, str]:
    """(line, problem) for a text with no BVH MOTION section: empty, cut short, or not a BVH at all."""
    first = next((line.split()[0] for line in lines if line.split()), "")
    if first == "HIERARCHY":
        return max(1, len(lines)), "no MOTION section (file truncated?)"
    if not first:
        return 1, "the file is empty: no MOTION section"
    if "\x00" in first:  # read as UTF-8, UTF-16 text is every other byte NUL
        return 1, "not a BVH file as read: it looks like UTF-16 text; save it as UTF-8 or ASCII"
    shown = first[:20] if first[:20].isprintable() else first[:20].encode("unicode_escape").decode()
    return 1, f"not a BVH file: it begins with '{shown}', not HIERARCHY (no MOTION section)"
