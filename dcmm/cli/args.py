"""Argument types of the ``dcmm`` command line: a bad value is one argparse error line naming the flag."""
from __future__ import annotations

import argparse
import math
import re

EXPORT_FPS = (1.0, 240.0)  # export frame rates (the server's range too)
MAX_SAMPLES = 10_000  # clips of one `dcmm sample` (all are generated in memory at once)
MAX_FILTER_FRAMES = 1000.0  # std of a low-pass, in frames (its kernel is allocated: 8 per frame)
MAX_THREADS = 256  # torch threads or worker processes (far more than cores only slows a command down)
MAX_WINDOW = 10_000  # frames per training window (the paper's: 30)
MAX_FADE_SECONDS = 60.0  # the exact-key warp's fade beyond the first and last key
MAX_BATCH = 65_536  # clips per training minibatch (100 million asked the allocator for terabytes)
MAX_WIDTH = 4096  # channels of one network stage (the wide generator's largest: 256)

def _finite(text: str) -> float:
    v = float(text)  # argparse reports a ValueError as "invalid _finite value"
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def _positive(text: str) -> float:
    v = _finite(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def _non_negative(text: str) -> float:
    v = _finite(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def _count(low: int, most: int | None = None):
    """An integer argument of at least ``low`` (and at most ``most``: a count that sizes memory)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{text!r} must be >= {low}")
        if most is not None and v > most:
            raise argparse.ArgumentTypeError(f"{text!r} must be <= {most}")
        return v
    parse.__name__ = f"integer >= {low}" if most is None else f"integer {low}-{most}"
    return parse


def _decay(text: str) -> float:
    """An EMA decay: 0 (off) up to, not including, 1 (1 never moves from the first weights)."""
    v = _finite(text)
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0 and < 1 (0 = off; 1 would keep the initial weights)")
    return v


def _device(text: str) -> str:
    """cpu, cuda, cuda:N or auto (torch's other names, meta or mps, are no device a run trains on here)."""
    if not re.fullmatch(r"cpu|auto|cuda(:[0-9]+)?", text):
        raise argparse.ArgumentTypeError(f"{text!r}: give cpu, cuda, cuda:N or auto")
    return text


def _odd(text: str) -> int:
    """A convolution kernel: odd, so that it keeps the clip's length (an even one made 31 frames of 30)."""
    v = _count(1)(text)
    if v % 2 == 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be odd (an even kernel changes the clip's length)")
    return v


def _bounded(low: float, most: float):
    """A finite number from ``low`` to ``most`` (a size in frames that sizes a filter in memory)."""
    def parse(text: str) -> float:
        v = _finite(text)
        if not low <= v <= most:
            raise argparse.ArgumentTypeError(f"{text!r} must be between {low:g} and {most:g}")
        return v
    parse.__name__ = f"number {low:g}-{most:g}"
    return parse


def _at_least(low: float, above: bool = False):
    """A finite number of at least ``low`` (greater than it with ``above``)."""
    def parse(text: str) -> float:
        v = _finite(text)
        if v < low or (above and v == low):
            raise argparse.ArgumentTypeError(f"{text!r} must be {'>' if above else '>='} {low:g}")
        return v
    parse.__name__ = f"number {'>' if above else '>='} {low:g}"
    return parse


def _export_fps(text: str) -> float:
    v = _finite(text)
    if not EXPORT_FPS[0] <= v <= EXPORT_FPS[1]:
        raise argparse.ArgumentTypeError(f"{text!r} is outside {EXPORT_FPS[0]:g}-{EXPORT_FPS[1]:g} fps")
    return v

