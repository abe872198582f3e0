"""Interactive editing server: a JSON API over :mod:`dcmm.search` and a browser editor page.

Start it with ``dcmm serve`` (loopback only unless ``--host`` says otherwise) or build the ASGI app
with :func:`dcmm.server.app.create_app`. The API is described by its OpenAPI document at
``/openapi.json``; the editor page is ``/``.
"""
from __future__ import annotations

__all__ = ["create_app"]


def create_app(*args, **kwargs):
    """See :func:`dcmm.server.app.create_app` (imported lazily: FastAPI is only needed here)."""
    from dcmm.server.app import create_app as _create_app

    return _create_app(*args, **kwargs)
