"""Session route: a token and an empty store for one editor page (the token contract is in
:mod:`dcmm.server.sessions`)."""
from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import JSONResponse

from dcmm.server.schemas import SessionResponse
from dcmm.server.sessions import TOKEN_HEADER
from dcmm.server.state import State

router = APIRouter(tags=["session"])


@router.get("/api/session", response_model=SessionResponse,
            responses={403: {"description": "a request from another site"},
                       401: {"description": "a server on the network: show the master token"}})
async def new_session(request: Request, state: State):
    """A token and an empty store for one editor page. Same origin only: a request another site's
    page sends (``Origin`` of another host, ``Sec-Fetch-Site`` other than same-origin or none) is
    refused. On a server listening on the network, only a caller showing the master token gets one."""
    fetch_site = request.headers.get("sec-fetch-site")
    if fetch_site not in (None, "same-origin", "none"):
        raise HTTPException(403, f"Sec-Fetch-Site {fetch_site!r}: a session is given to this server's own "
                                 "page only")
    sessions = state.sessions
    if not state.open_session and sessions.find(request.headers.get(TOKEN_HEADER)) is not sessions.master:
        raise HTTPException(401, f"this server listens on the network: open the editor with the URL "
                                 f"`dcmm serve` printed (it holds the token), or send {TOKEN_HEADER}")
    session = sessions.mint()
    return JSONResponse(SessionResponse(token=session.token, store_bytes=state.limits.store_bytes).model_dump(),
                        headers={"Cache-Control": "no-store"})
