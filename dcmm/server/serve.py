"""`dcmm serve` as a process: bind the port, load the model, write the token file, run uvicorn on the
bound socket, and remove the token file at the end, however the server stops (Ctrl-C or SIGTERM)."""
from __future__ import annotations

import contextlib
import errno
import json
import signal
import socket
import sys
from pathlib import Path

from dcmm.errors import InputError
from dcmm.server.app import create_app
from dcmm.server.sessions import serve_hosts, token_file, write_token_file


def serve(model: str | None, data: str | None, host: str, port: int, allow_host: list[str] | None) -> None:
    import uvicorn

    hosts, loopback = serve_hosts(host, allow_host)
    with listen(host, port) as sock:  # before the model loads and anything is written
        address, port = sock.getsockname()[:2]  # the numeric address bound; --port 0: the port the system chose
        if not loopback:
            print(f"dcmm serve: warning: listening on {host}, reachable from other machines; every request "
                  f"needs the token below, and Host must be one of {hosts}", file=sys.stderr)
        app = create_app(model, data, allowed_hosts=hosts)
        shown = hosts[0]  # the address, or for a wildcard (0.0.0.0) the first --allow-host name
        url = f"http://{f'[{shown}]' if ':' in shown else shown}:{port}/"
        path = write_token_file(token_file(address, port), url, app.state.token)
        print(f"DCMM editor: {url}#token={app.state.token}  (API description: /openapi.json)")
        print(f"token for scripts (header X-DCMM-Token): {app.state.token}  (also in {path}, owner-only)")
        # uvicorn stops on Ctrl-C or SIGTERM and then raises the signal again: SIGTERM (kill, a service
        # manager) then ends the command through the finally below, as Ctrl-C does, not past it
        previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
        try:
            with contextlib.suppress(KeyboardInterrupt, SystemExit):
                uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning")).run(sockets=[sock])
        finally:
            signal.signal(signal.SIGTERM, previous)
            remove_own_token_file(path, app.state.token)


def listen(host: str, port: int) -> socket.socket:
    """The server's socket, bound and listening before the token file is written: a port in use is one
    error line, and the token file of the server already on it is left alone."""
    try:
        return socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET)
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            raise InputError(f"port {port} on {host} is already in use (another dcmm serve?): stop that server "
                             "or choose another --port") from None
        raise InputError(f"cannot listen on {host} port {port}: {e.strerror or e}") from None


def remove_own_token_file(path: Path, token: str) -> None:
    """Delete the token file at exit only while it is still this server's (another may have written it)."""
    with contextlib.suppress(OSError, ValueError, AttributeError):  # gone, or not JSON: not this server's
        if json.loads(path.read_text()).get("token") == token:
            path.unlink()


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(0)
