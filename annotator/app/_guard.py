"""Who may talk to the server: Host and Origin checks on every request, a token beyond loopback.

A page on any web site can open a websocket to ``ws://127.0.0.1:8080``, and DNS rebinding lets
it fetch pages there under its own name; without these checks such a page could click, accept
and export labels. So every HTTP request and websocket handshake is refused (403) unless

- its ``Host`` names this server: ``localhost``, a loopback address, the bound host, or a name
  given with ``allow_hosts`` (a reverse proxy's); and
- its ``Origin``, when a browser sends one, is the page's own origin (same host and port as
  ``Host``): only pages this server served may connect; and
- when the server is reachable beyond loopback (or was started with ``--token``: on a shared
  machine every local user reaches loopback), it carries the server's secret token: in the
  printed URL's ``?token=`` or in the cookie the first such request sets.

viser has no hook for this, so ``guarded_start`` wraps the ``process_request`` of the
websockets server viser starts, and refuses to run at all if that wrapping did not happen.
"""

from __future__ import annotations

import hmac
import http
import ipaddress
import secrets
import socket
import threading
from dataclasses import dataclass
from typing import Callable, Iterable, Optional
from urllib.parse import parse_qs, urlsplit

WILDCARD_HOSTS = ("", "0.0.0.0", "::")
_LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the server on this machine."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            infos = socket.getaddrinfo(host, None)
        except OSError:
            return False
        return all(ipaddress.ip_address(info[4][0]).is_loopback for info in infos)


def _split_host(value: str) -> tuple[str, str]:
    """``host[:port]`` or ``[v6]:port`` -> (lower-case host, port string or "")."""
    value = value.strip().lower()
    if value.startswith("["):
        host, _, rest = value[1:].partition("]")
        return host, rest.lstrip(":")
    if value.count(":") == 1:
        host, _, port = value.partition(":")
        return host, port
    return value, ""


def machine_names() -> set[str]:
    """This machine's host names and addresses (the names a browser may use for a wildcard bind)."""
    names = {socket.gethostname().lower(), socket.getfqdn().lower()}
    for name in list(names):
        try:
            names.update(info[4][0].lower() for info in socket.getaddrinfo(name, None))
        except OSError:
            pass
    return {n for n in names if n}


@dataclass(frozen=True)
class AccessGuard:
    """The rules a request must meet (see the module docstring).

    Attributes:
        hosts: lower-case host names and addresses (no ports) ``Host`` may name.
        token: the secret every request must carry, or None (loopback only).
    """

    hosts: frozenset[str]
    token: Optional[str] = None

    @classmethod
    def for_bind(cls, host: str, allow_hosts: Iterable[str] = (), *, token: bool = False) -> "AccessGuard":
        """The guard of a server bound to ``host``: a token when it is reachable from elsewhere, or
        when ``token`` asks for one on loopback too (other users of a shared machine reach loopback)."""
        hosts = set(_LOOPBACK_NAMES) | {h.strip().lower() for h in allow_hosts if h.strip()}
        if host in WILDCARD_HOSTS:
            hosts |= machine_names()
        else:
            hosts.add(host.strip("[]").lower())
        secret = secrets.token_urlsafe(18) if token or not is_loopback(host) else None
        return cls(frozenset(hosts), secret)

    def cookie_name(self, port: int) -> str:
        return f"annotator-token-{port}"  # per port: two servers on one machine keep their own

    def refusal(self, headers, path: str, port: int) -> Optional[str]:
        """Why a request with these headers and path is refused, or None when it may go on."""
        hosts, origins = headers.get_all("Host"), headers.get_all("Origin")
        if len(hosts) != 1 or len(origins) > 1:
            return "want one Host header and at most one Origin header"
        host_header = hosts[0]
        host, _ = _split_host(host_header)
        if host not in self.hosts:
            return f"Host {host!r} is not this server (start it with --allow-host {host} if it is)"
        if origins:
            origin = origins[0]
            parts = urlsplit(origin)
            if parts.scheme not in ("http", "https") or parts.netloc.lower() != host_header.strip().lower():
                return f"Origin {origin!r} is not a page of this server"
        if self.token is not None and not self._has_token(headers, path, port):
            return "a valid token is required: open the URL the server printed"
        return None

    def token_in_query(self, path: str) -> bool:
        values = parse_qs(urlsplit(path).query).get("token", [])
        return any(hmac.compare_digest(v.encode(), self.token.encode()) for v in values) if self.token else False

    def _has_token(self, headers, path: str, port: int) -> bool:
        if self.token_in_query(path):
            return True
        name = self.cookie_name(port)
        for cookie_header in headers.get_all("Cookie"):
            for item in cookie_header.split(";"):
                key, _, value = item.strip().partition("=")
                if key == name and hmac.compare_digest(value.encode(), self.token.encode()):
                    return True
        return False

    def wrap(self, process_request: Optional[Callable]) -> Callable:
        """viser's ``process_request`` behind this guard (a 403 for refused requests)."""

        def guarded(connection, request):
            port = connection.local_address[1]
            reason = self.refusal(request.headers, request.path, port)
            if reason is not None:
                return connection.respond(http.HTTPStatus.FORBIDDEN, f"annotator: refused: {reason}\n")
            response = process_request(connection, request) if process_request is not None else None
            if response is not None and self.token is not None and self.token_in_query(request.path):
                # The printed URL's token becomes a cookie, so the page's scripts and its
                # websocket (which carry no query) are let in too.
                response.headers["Set-Cookie"] = (f"{self.cookie_name(port)}={self.token}; Path=/; "
                                                  "HttpOnly; SameSite=Strict")
            return response

        return guarded


_start_lock = threading.Lock()


def guarded_start(make_server: Callable[[], object], guard: AccessGuard):
    """Run ``make_server()`` (which starts a viser server) with ``guard`` on its websockets server.

    Raises RuntimeError, after stopping the server, when viser did not start its server
    through ``websockets.asyncio.server.serve`` (a viser release that changed how): serving
    unguarded is never the fallback.
    """
    import websockets.asyncio.server as ws_server

    installed = threading.Event()
    with _start_lock:  # the patch is process-wide for the moment viser starts
        original = ws_server.serve

        def serve(handler, *args, process_request=None, **kwargs):
            installed.set()
            return original(handler, *args, process_request=guard.wrap(process_request), **kwargs)

        ws_server.serve = serve
        try:
            server = make_server()
        finally:
            ws_server.serve = original
    if not installed.is_set():
        getattr(server, "stop", lambda: None)()
        raise RuntimeError("this viser release starts its server in a way the access guard cannot wrap; "
                           "refusing to serve without Host/Origin checks")
    return server
