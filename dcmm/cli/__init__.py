"""The ``dcmm`` command line. Flags live in :mod:`dcmm.cli.parser` only; every command
(:mod:`dcmm.cli.commands`) calls the public API.

Threads: torch's thread count is process-wide, so it is set here, once per command and before any
worker thread starts (``--threads``; the server's search workers and request threads all run at it),
and given back when the command returns. Nothing below (the search included) changes it.
"""
from __future__ import annotations

import contextlib
import errno
import os
import sys

import torch

from dcmm.cli.trainargs import _train_defaults, dry_run  # noqa: F401 (part of the CLI's tested surface)
from dcmm.cli.parser import build_parser
from dcmm.errors import DCMMError

__all__ = ["build_parser", "main"]


@contextlib.contextmanager
def _torch_threads(threads: int | None):
    """torch's thread count set to ``threads`` for the block (None: left as it is), then restored."""
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        if threads is not None:
            torch.set_num_threads(previous)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with _torch_threads(args.threads):
            args.fn(args)
    except DCMMError as e:  # a user error (BVHError, ModelFileError, InputError, ...): one line, no traceback
        print(f"dcmm {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file that cannot be read or written; its message names it
        print(f"dcmm {args.command}: error: {_os_message(e)}", file=sys.stderr)
        return 2
    return 0  # any other exception is a bug and shows its traceback


def _os_message(e: OSError) -> str:
    """``PATH: what is wrong`` for a file error, without Python's ``[Errno N]``."""
    if not (e.filename and e.strerror):
        return str(e)
    if e.errno == errno.EEXIST and not os.path.isdir(e.filename):  # a folder wanted where a file is
        return f"{e.filename}: exists and is not a folder (give a folder to write into)"
    target = f" -> {e.filename2}" if e.filename2 else ""
    return f"{e.filename}{target}: {e.strerror}"
