"""Deprecated: this module's contents moved, and every name it had is still importable from here for
one release, with a DeprecationWarning naming its new home:

    keys, settings, objective, search   :mod:`dcmm.search`
    slerp, interpolate, transition      :mod:`dcmm.paths` (``decode`` is ``decode_latents`` there)
    compose, compose_continuous         :mod:`dcmm.timeline`

``dcmm.edit.SearchConfig`` also takes the settings it had before they were split: ``max_iter`` (CMA-ES
generations, and a cap on the Adam and detail steps), ``restarts`` (CMA-ES runs or Adam starts) and
``gradient_only`` (now ``gradient_steps``), with their old meaning; ``threads`` is accepted and ignored
(a search runs at the process's torch thread count: :func:`dcmm.search.search_keys`).
"""
from __future__ import annotations

import functools
import importlib
import warnings

MOVED = {  # old name -> the module that holds it now
    **dict.fromkeys(["Key", "Segment", "key_from_motion"], "dcmm.search.keys"),
    **dict.fromkeys(["SearchResult", "search_keys"], "dcmm.search.run"),
    **dict.fromkeys(["METHODS", "DEFAULT_METHOD", "method_config"], "dcmm.search.config"),
    **dict.fromkeys(["channel_weights", "KeyObjective", "ordered_landing", "pose_error_deg"], "dcmm.search.objective"),
    **dict.fromkeys(["slerp", "decode", "lerp_details", "interpolate", "transition"], "dcmm.paths"),
    **dict.fromkeys(["crossfade_concat", "compose", "continuity_keys", "compose_continuous"], "dcmm.timeline"),
}
RENAMED = {"decode": "decode_latents"}  # old name -> its name in the module that holds it now
__all__ = sorted([*MOVED, "SearchConfig"])


@functools.cache
def _legacy_search_config():
    """SearchConfig as it was constructed before ``max_iter`` and ``restarts`` were split."""
    from dataclasses import fields

    from dcmm.search.config import SearchConfig, method_config

    class LegacySearchConfig(SearchConfig):
        def __init__(self, *, max_iter: int | None = None, restarts: int | None = None,
                     gradient_only: int | None = None, threads: int | None = None, **settings):
            if max_iter is not None or restarts is not None or gradient_only is not None:
                if gradient_only is not None:
                    settings["gradient_steps"] = gradient_only
                cfg = method_config("paper", max_iter=1000 if max_iter is None else max_iter, restarts=restarts,
                                    **settings)  # the old default cap: 1000 iterations per stage
                settings = {f.name: getattr(cfg, f.name) for f in fields(SearchConfig)}
            super().__init__(**settings)

    LegacySearchConfig.__name__ = LegacySearchConfig.__qualname__ = "SearchConfig"
    return LegacySearchConfig


def __getattr__(name: str):
    if name == "SearchConfig":
        where, value = "dcmm.search", _legacy_search_config()
    elif name in MOVED:
        value = getattr(importlib.import_module(MOVED[name]), RENAMED.get(name, name))
        where = "dcmm.search" if MOVED[name].startswith("dcmm.search.") else MOVED[name]  # the public path
    else:
        raise AttributeError(f"module 'dcmm.edit' has no attribute {name!r}")
    warnings.warn(f"dcmm.edit is deprecated: import {RENAMED.get(name, name)} from {where}", DeprecationWarning,
                  stacklevel=2)
    return value
