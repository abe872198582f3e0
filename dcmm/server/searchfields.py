"""The editor API's search fields, derived from :mod:`dcmm.search.config`: each option's name, type,
default, limits and description come from its one declaration there, so that a new search option
reaches the API with no edit here.

A field the API states a default for (``Option.http_default``: max_iter 300, tol, prior, weighting,
seed) has that default; every other field is optional, and left out it is the method's own value.
Numbers are bounded by the option's smallest valid value (or the editor's stricter ``http_low``) and
by ``most``, the largest value one request may ask for.
"""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field, create_model

from dcmm.search.config import DEFAULT_METHOD, METHOD_HELP, METHODS, OptionSpec, search_options


def _field(spec: OptionSpec) -> tuple[Any, Any]:
    """(annotation, pydantic Field) of one option."""
    o = spec.option
    kind = Literal[o.choices] if o.choices else spec.type
    annotation = kind if o.http_default is not None else kind | None
    bounds: dict[str, Any] = {}
    low = o.http_low if o.http_low is not None else o.low
    if spec.type in (int, float):
        if low is not None:
            bounds["gt" if o.above else "ge"] = spec.type(low)
        if o.most is not None:
            bounds["le"] = spec.type(o.most)
    if spec.type is float:
        bounds["allow_inf_nan"] = False
    return annotation, Field(o.http_default, description=o.help, **bounds)


def search_fields() -> dict[str, tuple[Any, Any]]:
    """``method`` and one field per search option (a switch on by default also as its negation, e.g.
    ``any_order``; the switch itself stays as the older spelling)."""
    fields: dict[str, tuple[Any, Any]] = {
        "method": (Literal[tuple(METHODS)], Field(DEFAULT_METHOD, description=METHOD_HELP))}
    for spec in search_options():
        o = spec.option
        if o.negation:
            fields[o.negation] = (bool, Field(False, description=o.negation_help))
            fields[spec.name] = (bool | None, Field(None, description=f"older switch: false is {o.negation}; "
                                                                      f"{o.help}"))
        else:
            fields[spec.name] = _field(spec)
    return fields


def search_request_model(base: type[BaseModel]) -> type[BaseModel]:
    """A request model holding the search fields, to be subclassed by a request (``base``: its config)."""
    return create_model("SearchFields", __base__=base, **search_fields())
