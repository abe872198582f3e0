"""The editing API's route functions, one APIRouter per area (its OpenAPI tag).

Every route is a thin function: it validates what the request models cannot, calls the public API
(:mod:`dcmm.search`, :mod:`dcmm.paths`, :mod:`dcmm.timeline`, :mod:`dcmm.generate`, :mod:`dcmm.transition`, :mod:`dcmm.posekeys`, through
:mod:`dcmm.server.items`), and stores or returns the result. Its state comes in one injected
parameter (:data:`dcmm.server.state.Ws`, or :data:`~dcmm.server.state.State` for public routes).
"""
from __future__ import annotations

from dcmm.server.routes import clips, edit, model, results, search, session

ROUTERS = [model.router, session.router, results.router, clips.router, search.router, edit.router]
