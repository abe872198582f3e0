"""The package's user-error classes (the lowest layer: nothing here imports the rest of dcmm).

A :class:`DCMMError` is a problem with what the user gave: a file, an argument, a setting, a
request value. Its message names that input and, where there is one, the fix. The CLI prints such
an error as one line and exits non-zero; the server answers it with a 4xx. Any other exception is a
bug and keeps its traceback.
"""
from __future__ import annotations


class DCMMError(Exception):
    """A user error (bad file, argument or setting); the message names it and the fix."""


class InputError(DCMMError, ValueError):
    """A value the user gave is out of range or malformed (an argument, a setting, a JSON field)."""


class UnknownNameError(DCMMError, KeyError):
    """A name the user gave (joint, channel) does not exist; the message lists the valid ones."""

    def __str__(self) -> str:  # KeyError would print the message quoted
        return str(self.args[0]) if self.args else ""
