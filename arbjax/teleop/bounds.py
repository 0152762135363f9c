"""What the teleop page's clients can hold, bounded (`BoundedServer`). Impure.

A threading TCP server for one request per connection, whose clients can hold at most
`MAX_CONNECTIONS` connections, `MAX_PER_CLIENT` of one address, of which `MAX_PENDING` may be
inside a request (the oldest is dropped for a newcomer, and any after `REQUEST_DEADLINE_S`, the
one deadline for a request's head and body); a newcomer past a connection bound takes the slot
of the oldest unfinished request within that bound, or is answered 503. At most `MAX_STREAMS`
live views: one whose write has been stuck for `STREAM_STALE_S` gives its slot to a newcomer.
The handler reports a request's start and end (`request_started`, `request_done`).
"""

from __future__ import annotations

import socket
import socketserver
import sys
import threading
import time

from arbjax.teleop import framing

MAX_STREAMS = 16  # live views (`GET /events`) at once
MAX_CONNECTIONS = 128  # connections at once; a newcomer past it takes the oldest unfinished request's, or gets 503
MAX_PER_CLIENT = 64  # connections at once from one client address; past it likewise
MAX_PENDING = 32  # connections whose request is still arriving; more evict the oldest
REQUEST_DEADLINE_S = 3.0  # a request's head and body must arrive within this (slowloris, slow bodies)
STREAM_STALE_S = 2.0  # a live view whose frame write has been stuck this long gives up its slot
STREAM_SNDBUF = 64 * 1024  # a live view's send buffer: a reader that stops is seen within seconds


class _Stream:
    """One live view: its socket, and when its last frame write finished."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.progress = time.monotonic()
        self.evicted = False


class BoundedServer(socketserver.ThreadingTCPServer):
    """`socketserver.ThreadingTCPServer` with the bounds above."""

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64

    def __init__(self, address, handler):
        super().__init__(address, handler)
        self._guard = threading.Lock()
        self.connections = 0
        self.refused = 0
        self.dropped = 0  # connections cut for a slow request
        self._dropped: set[socket.socket] = set()  # those still open
        self._pending: dict[socket.socket, float] = {}  # request not yet read: when it started
        self._clients: dict[str, int] = {}  # connections per client address
        self._owner: dict[socket.socket, str] = {}
        self._streams: list[_Stream] = []
        self._watchdog = threading.Thread(target=self._watch, name="teleop-header-deadline", daemon=True)
        self._watchdog.start()
    def process_request(self, request, client_address):
        client = str(client_address[0])
        evict = None
        with self._guard:
            mine = self._clients.get(client, 0)
            full = self.connections >= MAX_CONNECTIONS or mine >= MAX_PER_CLIENT
            if full:  # the oldest unfinished request, of this client if its own bound is the one reached
                held = [s for s in self._pending if mine < MAX_PER_CLIENT or self._owner.get(s) == client]
                if held:
                    evict = min(held, key=self._pending.get)
                    del self._pending[evict]
                    self.dropped += 1
                else:
                    self.refused += 1
            if not full or evict is not None:
                self.connections += 1
                self._clients[client] = mine + 1
                self._owner[request] = client
                self._pending[request] = time.monotonic()  # its request must arrive within the deadline
        if evict is not None:
            self._drop(evict)
        elif full:
            try:
                request.sendall(framing.response(503, "Service Unavailable", []))
            except OSError:
                pass
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._guard:
                self.connections -= 1
                self._pending.pop(request, None)
                self._dropped.discard(request)
                client = self._owner.pop(request, None)
                if client is not None:
                    self._clients[client] -= 1
                    if not self._clients[client]:
                        del self._clients[client]

    def request_started(self, sock: socket.socket) -> None:
        """A request is being read on `sock`: it must arrive whole within the deadline, and the
        oldest unfinished one gives way past `MAX_PENDING`."""
        oldest = None
        with self._guard:
            started = self._pending.pop(sock, time.monotonic())
            if len(self._pending) >= MAX_PENDING:
                oldest = min(self._pending, key=self._pending.get)
                del self._pending[oldest]
                self.dropped += 1
            self._pending[sock] = started
        if oldest is not None:
            self._drop(oldest)

    def _drop(self, sock: socket.socket) -> None:
        with self._guard:
            self._dropped.add(sock)
        cut(sock)

    def was_dropped(self, sock: socket.socket) -> bool:
        """Whether the server cut `sock` for a slow request (its reader then sees the end of it)."""
        with self._guard:
            return sock in self._dropped

    def request_done(self, sock: socket.socket) -> None:
        with self._guard:
            self._pending.pop(sock, None)

    def _watch(self) -> None:
        while True:
            time.sleep(0.25)
            now = time.monotonic()
            with self._guard:
                late = [s for s, t in self._pending.items() if now - t > REQUEST_DEADLINE_S]
                for sock in late:
                    del self._pending[sock]
                self.dropped += len(late)
            for sock in late:
                self._drop(sock)

    def open_stream(self, sock: socket.socket) -> _Stream | None:
        """A live-view slot for `sock`, taken from a stuck one if all are held; None if none is."""
        now = time.monotonic()
        stuck = None
        with self._guard:
            if len(self._streams) >= MAX_STREAMS:
                stale = [st for st in self._streams if now - st.progress > STREAM_STALE_S]
                if not stale:
                    return None
                stuck = min(stale, key=lambda st: st.progress)
                stuck.evicted = True
                self._streams.remove(stuck)
            stream = _Stream(sock)
            self._streams.append(stream)
        if stuck is not None:
            print(f"teleop: a live view {STREAM_STALE_S:.0f} s behind gave its slot to a new one", file=sys.stderr)
            cut(stuck.sock)
        return stream

    def close_stream(self, stream: _Stream) -> None:
        with self._guard:
            if stream in self._streams:
                self._streams.remove(stream)

    @property
    def streams(self) -> int:
        with self._guard:
            return len(self._streams)


def cut(sock: socket.socket) -> None:
    """Ends a connection from another thread: its blocked read or write returns at once."""
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
