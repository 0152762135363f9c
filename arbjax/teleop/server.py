"""The teleoperation page's HTTP front: a threading TCP server, requests framed by h11. Impure.

`make_server` serves the page (`GET /`), a Server-Sent-Events stream of frames (`GET /events`),
the latest frame (`GET /state`) and messages (`POST /api`, `arbjax.teleop.protocol`) with one
thread per connection. Each stream thread sends the newest frame when it can and skips the
ones it missed; a stalled client's writes time out on its own thread, so the simulation never
waits on a socket.

Each connection carries one request and its response (`arbjax.teleop.framing` reads it as RFC
9112 section 6 says: a repeated Content-Length or any Transfer-Encoding is a 400, and nothing
after a request is read as another). Every request must carry a `Host` this server answers to
and an `Origin` (if any) of this server, else 403; beyond loopback also the access token
printed at start. What clients can hold is bounded (`TeleopServer`): connections, in all and
per client address, requests still arriving (each within one deadline, head and body), live views.

The pieces of a session are re-exported here (`Session`, `TeleopConfig`, `load_run`, ...) for the
callers that build a server from them.
"""

from __future__ import annotations

import hmac
import http
import importlib.resources
import json
import secrets
import socket
import socketserver
import sys
import threading
import time
import urllib.parse
from typing import Any

from arbjax.teleop import framing
from arbjax.teleop.actors import CompiledStep, LoadedRun, load_run
from arbjax.teleop.bounds import (
    MAX_CONNECTIONS,
    MAX_PENDING,
    MAX_PER_CLIENT,
    MAX_STREAMS,
    REQUEST_DEADLINE_S,
    STREAM_SNDBUF,
    STREAM_STALE_S,
    BoundedServer,
)
from arbjax.teleop.protocol import (
    MAX_BODY_BYTES,
    MESSAGE_TYPES,
    MessageError,
    NotDriving,
    client_id,
    finite,
    parse_message,
    rounded,
)
from arbjax.teleop.session import Session, TeleopConfig, is_loopback

__all__ = ["MAX_BODY_BYTES", "MAX_CONNECTIONS", "MAX_PENDING", "MAX_PER_CLIENT", "MAX_STREAMS", "MESSAGE_TYPES",
           "REQUEST_DEADLINE_S", "STREAM_STALE_S", "CompiledStep", "Handler", "LoadedRun", "MessageError", "NotDriving",
           "Session", "TeleopConfig", "TeleopServer", "client_id", "finite", "is_loopback", "load_run",
           "make_server", "page_html", "parse_message", "rounded", "serve_in_thread"]

# Browsers' idle Server-Sent-Events connections get a comment line this often.
KEEPALIVE_S = 10.0


def page_html() -> bytes:
    """The single static page shipped in the package."""
    return (importlib.resources.files("arbjax.teleop") / "static" / "index.html").read_bytes()


_PAGE_CSP = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; connect-src 'self'; "
             "img-src data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


class TeleopServer(BoundedServer):
    """The page's server (bounded as `arbjax.teleop.bounds` says), holding the session and the
    names it answers to."""

    def __init__(self, address, session: Session, allow_hosts: tuple[str, ...] = ()):
        host = address[0]
        self.address_family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
        super().__init__((host.strip("[]"), address[1]), Handler)
        self.session = session
        self.page = page_html()
        # Beyond loopback every request needs the secret (made here unless given), as Jupyter does.
        token = session.config.access_token
        self.access_token = token if token is not None or is_loopback(host) else secrets.token_urlsafe(24)
        port = self.server_address[1]
        names = {host if ":" not in host or host.startswith("[") else f"[{host}]", *allow_hosts}
        if is_loopback(host):
            names |= {"localhost", "127.0.0.1", "[::1]"}
        names = {n.lower() for n in names}  # host names compare case-insensitively
        self.allowed_hosts = frozenset({f"{n}:{port}" for n in names} | ({*names} if port == 80 else set()))
        self.allowed_origins = frozenset(f"http://{h}" for h in self.allowed_hosts)

    def handle_error(self, request, client_address):
        """A client that left mid-request is one line; anything else is a bug and keeps its traceback."""
        err = sys.exc_info()[1]
        if isinstance(err, OSError):
            print(f"teleop: client {client_address[0]}:{client_address[1]} disconnected "
                  f"({type(err).__name__})", file=sys.stderr)
        else:
            super().handle_error(request, client_address)

    @property
    def url(self) -> str:
        host = self.server_address[0]
        host = f"[{host}]" if ":" in host else host
        # Quoted: a token's "+", "&", "#" or "%" would otherwise read back as another token.
        query = f"?token={urllib.parse.quote(self.access_token, safe='')}" if self.access_token else ""
        return f"http://{host}:{self.server_address[1]}/{query}"


class Handler(socketserver.BaseRequestHandler):
    """One connection: its request (`framing.read_request`), the Host and Origin check, the
    response, then the close."""

    server: TeleopServer
    timeout = 5.0  # socket timeout: a stalled client is dropped after this, on its own thread

    def handle(self) -> None:
        sock = self.request
        sock.settimeout(self.timeout)
        self.server.request_started(sock)
        try:
            self.req = framing.read_request(lambda: sock.recv(65536), MAX_BODY_BYTES)
        except framing.BadRequest as err:
            self.server.request_done(sock)
            if self.server.was_dropped(sock):  # cut for its slowness: no one to answer
                return
            try:
                self._refuse(err.status, err.reason)
                self._close()
            except OSError:
                pass
            return
        except (framing.ClientGone, OSError):  # the client left, or ran past the deadline: nothing to answer
            return
        finally:
            self.server.request_done(sock)
        try:
            if self._origin_ok():
                {"GET": self.do_GET, "POST": self.do_POST, "OPTIONS": self.do_OPTIONS}.get(
                    self.req.method, self._no_method)()
            self._close()
        except OSError:  # the client left mid-response: one line, not a traceback
            pass

    def _close(self) -> None:
        """Ends the connection after the response: no more is sent, and what the client still
        sends is read briefly and dropped, so that the response is not lost to a reset."""
        sock = self.request
        try:
            sock.shutdown(socket.SHUT_WR)
            sock.settimeout(0.5)
            for _ in range(16):
                if not sock.recv(65536):
                    break
        except OSError:
            pass

    def _write(self, data: bytes) -> None:
        self.request.sendall(data)

    def _send(self, code: int, body: bytes, content_type: str, extra: dict[str, str] | None = None) -> None:
        headers = [("Server", "arbjax-teleop"), ("Content-Type", content_type), ("Cache-Control", "no-store"),
                   ("X-Content-Type-Options", "nosniff"), ("Referrer-Policy", "no-referrer"), *(extra or {}).items()]
        self._write(framing.response(code, http.HTTPStatus(code).phrase, headers, body))

    def _json(self, code: int, obj: dict[str, Any]) -> None:
        self._send(code, json.dumps(obj).encode(), "application/json")

    def _refuse(self, code: int, reason: str) -> None:
        if code == 400:
            self.server.session.count_rejected()
        self._json(code, {"ok": False, "error": reason})

    def _no_method(self) -> None:
        self._refuse(405, f"method {self.req.method!r} is not supported")

    @property
    def path(self) -> str:
        return self.req.target

    @property
    def headers(self) -> dict[str, str]:
        return self.req.headers

    def _origin_ok(self) -> bool:
        secret = self.server.access_token
        if secret is not None:
            query = urllib.parse.parse_qs(urllib.parse.urlsplit(self.path).query)
            given = self.headers.get("x-arbjax-access") or (query.get("token") or [""])[0]
            if not hmac.compare_digest(given.encode(), secret.encode()):
                self._refuse(403, "an access token is required: open the URL the server printed at start")
                return False
        host = self.headers.get("host")
        if host is None or host.lower() not in self.server.allowed_hosts:
            self._refuse(403, f"Host {host!r} is not served here")
            return False
        origin = self.headers.get("origin")
        if origin is not None and origin.lower() not in self.server.allowed_origins:
            self._refuse(403, f"Origin {origin!r} refused: only {sorted(self.server.allowed_origins)}")
            return False
        return True

    def do_GET(self):  # noqa: N802 - the method names http.server uses
        if not self._origin_ok():
            return
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            self._send(200, self.server.page, "text/html; charset=utf-8", {"Content-Security-Policy": _PAGE_CSP})
        elif path == "/state":
            _, frame = self.server.session.wait_frame(-1, 0)
            self._send(200, frame, "application/json")
        elif path == "/events":
            self._events()
        else:
            self._refuse(404, f"no such page {path!r}")

    def do_POST(self):  # noqa: N802
        if not self._origin_ok():
            return
        if self.path.split("?", 1)[0] != "/api":
            self._refuse(404, f"no such endpoint {self.path!r}")
            return
        ctype = self.headers.get("content-type", "")
        if ctype.split(";")[0].strip().lower() != "application/json":
            self._refuse(415, f"Content-Type {ctype!r}: expected application/json")
            return
        if "content-length" not in self.headers:  # framing.read_request has checked the one given
            self._refuse(411, "Content-Length: a length in bytes is required")
            return
        body = self.req.body
        session = self.server.session
        try:
            msg = parse_message(body, session.num_goals, session.run.methods)
        except MessageError as err:
            self._refuse(400, str(err))
            return
        token = self.headers.get("x-arbjax-session")
        if msg["type"] == "claim":
            token, driver = session.claim(token)
            self._json(200, {"ok": True, "driving": token is not None, "token": token, "driver": driver})
            return
        try:
            session.post(msg, token, local=False)
        except NotDriving as err:
            self._json(403, {"ok": False, "driving": False, "error": str(err)})
            return
        self._json(200, {"ok": True})

    def do_OPTIONS(self):  # noqa: N802 - no cross-origin use: preflights are refused
        if self._origin_ok():
            self._refuse(405, "OPTIONS is not supported")

    def _events(self) -> None:
        session = self.server.session
        stream = self.server.open_stream(self.request)
        if stream is None:
            self._refuse(503, f"more than {MAX_STREAMS} live views open")
            return
        try:
            self.request.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, STREAM_SNDBUF)
            self.request.settimeout(STREAM_STALE_S + 1.0)
        except OSError:
            pass
        try:
            # No Content-Length: the stream ends when the connection closes (RFC 9112 section 6.3).
            self._write(b"HTTP/1.1 200 OK\r\nServer: arbjax-teleop\r\nContent-Type: text/event-stream\r\n"
                        b"Cache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\nConnection: close\r\n\r\n")
            last, idle = 0, time.monotonic()
            while not session.stopping and not stream.evicted:
                seq, frame = session.wait_frame(last, timeout=1.0)
                if seq > last:
                    self._write(b"data: " + frame + b"\n\n")
                    last, idle = seq, time.monotonic()
                elif time.monotonic() - idle > KEEPALIVE_S:
                    self._write(b": keepalive\n\n")
                    idle = time.monotonic()
                stream.progress = time.monotonic()
        except OSError:  # the client left, stalled past the socket timeout, or was evicted
            pass
        finally:
            self.server.close_stream(stream)


def make_server(session: Session) -> TeleopServer:
    """Binds the HTTP server for a session (not yet serving: call `serve_forever`)."""
    cfg = session.config
    return TeleopServer((cfg.host, cfg.port), session, cfg.allow_hosts)


def serve_in_thread(session: Session) -> tuple[TeleopServer, threading.Thread]:
    """Starts the session and its server on background threads; returns them (for tests)."""
    server = make_server(session)
    session.start()
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True)
    thread.start()
    return server, thread
