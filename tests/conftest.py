"""Shared fixtures: the real motion archive (or a skip), its clips, and the synthetic BVH builder.

The real data (Bandai-Namco-Research-Motiondataset-2, CC BY-NC 4.0) is read straight out of its
zip and never copied into the repository. It is looked up in ``$DCMM_DATA`` (the zip itself or
a folder holding it) and then in ``../shared/data/`` next to the repository.
"""
from __future__ import annotations

import os
import platform

# The pinned outputs (tests/test_search_pinned.py) were captured with AVX2 kernels. An AVX-512 machine
# rounds differently in torch, MKL, oneDNN and numpy, and a search amplifies the last bit into another
# result (measured: 13 of the 18 tiny cases). On x86 the suite runs on the AVX2 kernels everywhere, so
# the constants hold on both kinds of machine; set here, before numpy and torch are imported (nothing
# imports them earlier), and a value the user exported wins.
if platform.machine().lower() in ("x86_64", "amd64"):
    for _name, _value in {"ATEN_CPU_CAPABILITY": "avx2", "MKL_ENABLE_INSTRUCTIONS": "AVX2",
                          "ONEDNN_MAX_CPU_ISA": "AVX2", "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR"}.items():
        os.environ.setdefault(_name, _value)

# One torch (OpenMP) thread, as the CLI runs by default (--threads 1): at torch's default of one thread per
# core, a test beside any other busy process waits on that core at every operation. Measured on a 2-core
# machine with a training run on the other core: a 12-step training test took 178 s on two threads and
# 5 s on one. Subprocesses (DDP workers, `dcmm serve`) inherit it; a value the user exported wins.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import zipfile  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

from tests.synthetic import make_bvh_text  # noqa: E402

# Property and fuzz tests are derandomized by default (a fixed seed, no example database), so a
# failure reproduces on every run and never blocks a submission at random; the failing example and
# its reproduction blob are printed. HYPOTHESIS_PROFILE=explore draws fresh examples on each run.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

ZIP_NAME = "bandai-namco-motiondataset-2.zip"
DEFAULT_ZIP = Path(__file__).resolve().parents[2] / "shared/data" / ZIP_NAME


def find_real_zip() -> Path | None:
    """The real archive, or None. ``$DCMM_DATA`` may name the zip or a folder containing it."""
    env = os.environ.get("DCMM_DATA")
    candidates = []
    if env:
        p = Path(env)
        candidates += [p, p / ZIP_NAME]
    candidates.append(DEFAULT_ZIP)
    for c in candidates:
        if c.is_file() and zipfile.is_zipfile(c):
            return c
    return None


NO_DATA_REASON = (f"real motion data not found: set DCMM_DATA to {ZIP_NAME} (or its folder), or put it at "
                  f"{DEFAULT_ZIP}")


def real_members(path: Path) -> list[str]:
    with zipfile.ZipFile(path) as zf:
        return sorted(n for n in zf.namelist() if n.lower().endswith(".bvh"))


def spread(members: list[str], n: int) -> list[str]:
    """``n`` members spread evenly over the (sorted) archive, so every content is represented."""
    if n >= len(members):
        return list(members)
    step = len(members) / n
    return [members[int(i * step)] for i in range(n)]


@pytest.fixture(scope="session")
def real_zip() -> Path:
    """Path of the real archive; skips the test when it is absent."""
    path = find_real_zip()
    if path is None:
        pytest.skip(NO_DATA_REASON)
    return path


@pytest.fixture(scope="session")
def real_texts(real_zip):
    """Read ``n`` real clips (spread over the archive) as ``[(name, text)]``; cached per n."""
    cache: dict[int, list[tuple[str, str]]] = {}

    def get(n: int) -> list[tuple[str, str]]:
        if n not in cache:
            with zipfile.ZipFile(real_zip) as zf:
                cache[n] = [(f"{real_zip}::{m}", zf.read(m).decode("utf-8"))
                            for m in spread(real_members(real_zip), n)]
        return cache[n]

    return get


@pytest.fixture(scope="session")
def real_motions(real_texts):
    """Parsed real clips: ``real_motions(n)`` -> list of Motion (cached per n)."""
    from dcmm.io.bvh import parse_bvh

    cache: dict[int, list] = {}

    def get(n: int):
        if n not in cache:
            cache[n] = [parse_bvh(text, name) for name, text in real_texts(n)]
        return cache[n]

    return get


@pytest.fixture
def make_bvh():
    """The synthetic BVH builder (:func:`synthetic.make_bvh_text`) as a fixture."""
    return make_bvh_text
