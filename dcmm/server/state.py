"""What the route functions are given: the server's shared state and, per request, the caller's session.

:func:`dcmm.server.app.create_app` builds one :class:`EditorState` (the model, the limits, the
sessions, the job queue, the data root) and keeps it as ``app.state.editor``. A route declares a
parameter of type :data:`Ws` (a :class:`Workspace`: that state and the caller's session, injected
by FastAPI) or, for the public routes, :data:`State`; no route closes over anything.
"""
from __future__ import annotations

import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Annotated

import torch
from fastapi import Depends, HTTPException, Request

from dcmm.features import FeatureSpec
from dcmm.modelfile import LoadedModel
from dcmm.server.dataroot import DataRoot
from dcmm.server.jobs import JobQueue
from dcmm.server.limits import ServerLimits
from dcmm.server.sessions import Sess, Session, Sessions, Store


@dataclass
class EditorState:
    """Everything the requests of one app share."""

    model: LoadedModel  # a DCMM generator model (kind "dcmm")
    model_name: str  # how GET /api/info names it (the model file's name)
    limits: ServerLimits
    sessions: Sessions  # the master token's session and the editor pages'
    jobs: JobQueue
    data: DataRoot | None  # clips /api/data/* lists and opens; None: no data root
    # Transitions and timelines are made within their request (seconds each, not queued as searches are):
    # at most this many at once, so that a burst of them cannot take every request thread.
    blocking: threading.BoundedSemaphore = field(default_factory=lambda: threading.BoundedSemaphore(MAX_BLOCKING))

    @property
    def G(self) -> torch.nn.Module:
        return self.model.net

    @property
    def spec(self) -> FeatureSpec:
        return self.model.spec

    @property
    def frames(self) -> int:
        """T: frames of one generated clip."""
        return self.G.frames


MAX_BLOCKING = 2


@contextmanager
def one_of_few(state: EditorState):
    """Hold one of ``state.blocking``'s places for a transition or timeline made in the request; 429 when
    every place is taken (the client tries again: nothing waits unbounded in the server)."""
    if not state.blocking.acquire(blocking=False):
        raise HTTPException(429, f"{MAX_BLOCKING} transitions or timelines are being made already; try again "
                                 "when one has ended")
    try:
        yield
    finally:
        state.blocking.release()


@dataclass
class Workspace:
    """One request's view: the server's state and the caller's session (its store)."""

    state: EditorState
    session: Session

    @property
    def store(self) -> Store:
        return self.session.store

    @property
    def spec(self) -> FeatureSpec:
        return self.state.spec

    @property
    def G(self) -> torch.nn.Module:
        return self.state.G

    @property
    def frames(self) -> int:
        return self.state.frames

    @property
    def limits(self) -> ServerLimits:
        return self.state.limits


async def editor_state(request: Request) -> EditorState:
    return request.app.state.editor


async def workspace(request: Request, session: Sess) -> Workspace:
    """The caller's workspace (the session's token was checked before the body was read)."""
    return Workspace(request.app.state.editor, session)


State = Annotated[EditorState, Depends(editor_state)]
Ws = Annotated[Workspace, Depends(workspace)]
