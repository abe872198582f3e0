"""Deprecated: the exact-key warp is :mod:`dcmm.search.warp`. Every name is still importable from
here for one release, with a DeprecationWarning."""
from __future__ import annotations

import warnings


def __getattr__(name: str):
    from dcmm.search import warp

    value = getattr(warp, name)  # AttributeError for a name the warp never had
    warnings.warn(f"dcmm.warp is deprecated: import {name} from dcmm.search.warp", DeprecationWarning, stacklevel=2)
    return value
