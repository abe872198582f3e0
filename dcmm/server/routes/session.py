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
                       401: {"description": "no master token: open the editor with the URL `dcmm serve` printed"}})
async def new_session(request: Request, state: State):
    """A token and an empty store for one editor page, for a caller showing the master token (the page
    reads it from the ``#token=`` of the URL `dcmm serve` prints; a loopback port is open to every user of
    the machine, the 0600 token file and the printed URL only to the one who started it). Same origin
    only: a request another site's page sends (``Origin`` of another host, ``Sec-Fetch-Site`` other than
    same-origin or none) is refused."""
    fetch_site = request.headers.get("sec-fetch-site")
    if fetch_site not in (None, "same-origin", "none"):
        raise HTTPException(403, f"Sec-Fetch-Site {fetch_site!r}: a session is given to this server's own "
                                 "page only")
    sessions = state.sessions
    if sessions.find(request.headers.get(TOKEN_HEADER)) is not sessions.master:
        raise HTTPException(401, f"open the editor with the URL `dcmm serve` printed (its #token= is the master "
                                 f"token), or send the master token in {TOKEN_HEADER}")
    session = sessions.mint()
    return JSONResponse(SessionResponse(token=session.token, store_bytes=state.limits.store_bytes).model_dump(),
                        headers={"Cache-Control": "no-store"})
