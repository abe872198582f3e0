"""Where a measured result came from: the code, the command, the data and the machine.

Every benchmark JSON and evaluation report records :func:`provenance` under ``"provenance"``, so a
number can be traced to the commit that made it, rerun with the same command and seeds, and compared
only with numbers from the same kind of CPU (speeds are compared as ratios within one run).
"""
from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout if r.returncode == 0 else None


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def machine() -> dict:
    """The CPU and thread settings a timing depends on."""
    import torch

    cpu = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu or platform.processor() or None, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "python": platform.python_version(), "platform": platform.platform()}


def provenance(seeds: dict | None = None, data: list[str | os.PathLike] | None = None, **extra) -> dict:
    """``{"commit", "dirty", "command", "seeds", "data": {path: sha256}, "machine", "time", ...}``.

    ``dirty`` lists files changed since the commit (a result from uncommitted code says so);
    ``data`` files are hashed whole (a prepared dataset of a few hundred MB takes about a second).
    """
    status = _git("status", "--porcelain", "--untracked-files=no")
    commit = _git("rev-parse", "HEAD")
    return {"commit": commit.strip() if commit else None,
            "dirty": [ln[3:] for ln in status.splitlines() if ln.strip()] if status else [],
            "command": " ".join([Path(sys.executable).name, *sys.argv]),
            "seeds": seeds or {},
            "data": {str(p): sha256_file(p) for p in (data or []) if p is not None and Path(p).is_file()},
            "machine": machine(),
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            **extra}
