"""The teleop server under load, on loopback: 140 slow bodies (headers, then a body byte every
2 s, reconnecting when cut), 400 drip-fed connections, then 50 clients for 30 s of which one drives. Prints what the server held, whether the page loaded, the tick rate, and
which clients each recording's inputs came from (one, the driver's, if nothing mixed).

    python benchmarks/teleop_load.py                     # every phase; records the figures
    python benchmarks/teleop_load.py --only slow-bodies  # the slow bodies alone (12 s); records nothing

Uses the tests' tiny run (tests/teleop_fixtures.py); every address is 127.0.0.1. Records its
figures in results/ (and this folder's README.md).
"""

from __future__ import annotations

import argparse
import http.client
import json
import pathlib
import socket
import sys
import tempfile
import threading
import time
import types

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _common import append_results, command_line, markdown_table  # noqa: E402
from teleop_fixtures import loaded_run  # noqa: E402

from arbjax.teleop import recording, server  # noqa: E402

DRIPS, CLIENTS, SECONDS = 400, 50, 30.0
SLOW_BODIES, SLOW_SECONDS = 140, 12.0


def request(address, method, path, body=None, headers=None):
    conn = http.client.HTTPConnection(*address, timeout=10)
    h = {"Host": f"127.0.0.1:{address[1]}", **(headers or {})}
    if body is not None:
        h["Content-Type"] = "application/json"
    conn.request(method, path, body=body, headers=h)
    reply = conn.getresponse()
    data = reply.read()
    conn.close()
    return reply.status, data


def slow_bodies(address) -> list[str]:
    """SLOW_BODIES connections that send a request's head, then one body byte every 2 s (each
    reconnects when the server cuts it), while the page is loaded every 0.5 s."""
    head = (b"POST /api HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nContent-Type: application/json\r\n"
            b"Content-Length: 200\r\n\r\n" % address[1])
    stop = time.monotonic() + SLOW_SECONDS
    cut = [0]

    def slow(i):
        while time.monotonic() < stop:
            try:
                s = socket.create_connection(address, timeout=5)
                s.sendall(head)
                while time.monotonic() < stop:
                    time.sleep(2.0)
                    s.sendall(b" ")
            except OSError:
                cut[0] += 1
                time.sleep(0.1)

    threads = [threading.Thread(target=slow, args=(i,), daemon=True) for i in range(SLOW_BODIES)]
    for t in threads:
        t.start()
    time.sleep(3.0)
    loads = []
    while time.monotonic() < stop - 0.5:
        t0 = time.monotonic()
        try:
            status, _ = request(address, "GET", "/")
        except OSError as err:
            status = type(err).__name__
        loads.append((status, time.monotonic() - t0))
        time.sleep(0.5)
    for t in threads:
        t.join()
    ok = [t for status, t in loads if status == 200]
    others = [s for s, _ in loads if s != 200]
    print(f"{SLOW_BODIES} slow bodies for {SLOW_SECONDS:.0f} s ({cut[0]} cut and reconnected): the page loaded "
          f"{len(ok)} of {len(loads)} times, slowest {max(ok, default=float('nan')):.3f} s; other answers {others}")
    return [f"{SLOW_BODIES} slow bodies (a body byte every 2 s) for {SLOW_SECONDS:.0f} s",
            f"page loaded {len(ok)} of {len(loads)} times, slowest {max(ok, default=float('nan')):.3f} s"
            + (f"; other answers {sorted(set(map(str, others)))}" if others else "")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=("slow-bodies",), default=None,
                        help="run this phase alone and print its figures (nothing is recorded)")
    args = parser.parse_args()
    tmp = pathlib.Path(tempfile.mkdtemp())
    _, run, compiled = loaded_run(types.SimpleNamespace(getbasetemp=lambda: tmp))
    config = server.TeleopConfig(record_dir=str(tmp / "rec"), end_pause_s=0.0, port=0, method="direct",
                                 assign_goals=True)
    session = server.Session(run, config, compiled)
    srv, thread = server.serve_in_thread(session)
    address = srv.server_address[:2]
    rows = [slow_bodies(address)]
    if args.only == "slow-bodies":
        srv.shutdown()
        session.stop()
        srv.server_close()
        thread.join(timeout=5)
        return

    drips = []
    for _ in range(DRIPS):
        try:
            d = socket.create_connection(address, timeout=5)
            d.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1")
            drips.append(d)
        except OSError:
            pass
    time.sleep(0.5)
    print(f"{len(drips)} drip-fed connections opened: the server holds {srv.connections}, "
          f"{threading.active_count()} threads in this process")
    t0 = time.monotonic()
    status, _ = request(address, "GET", "/")
    page_s = time.monotonic() - t0
    print(f"the page meanwhile: HTTP {status} in {page_s:.3f} s")
    rows.append([f"{len(drips)} drip-fed headers", f"server holds {srv.connections}; page HTTP {status} in {page_s:.3f} s"])

    token = json.loads(request(address, "POST", "/api", b'{"type":"claim"}')[1])["token"]
    stats = {"driver_ok": 0, "others_403": 0, "others_ok": 0, "errors": 0}
    lock = threading.Lock()
    stop = time.monotonic() + SECONDS

    def client(i):
        while time.monotonic() < stop:
            try:
                headers = {"X-Arbjax-Session": token} if i == 0 else {}
                status, _ = request(address, "POST", "/api", b'{"type":"input","action":[1,0]}', headers)
                with lock:
                    key = "driver_ok" if i == 0 else ("others_403" if status == 403 else "others_ok")
                    stats[key] += 1
                if i % 5 == 1:
                    request(address, "GET", "/state")
            except OSError:
                with lock:
                    stats["errors"] += 1
            time.sleep(0.05)

    ticks0, t0 = session.ticks, time.monotonic()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(CLIENTS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.monotonic() - t0
    rate = (session.ticks - ticks0) / elapsed
    print(f"{CLIENTS} clients for {SECONDS:.0f} s: {stats}; {rate:.1f} ticks/s; "
          f"slow requests cut {srv.dropped}, refused {srv.refused}")
    rows.append([f"{CLIENTS} clients for {SECONDS:.0f} s, one driving",
                 f"driver {stats['driver_ok']} ok, others {stats['others_403']} x 403 and {stats['others_ok']} ok, "
                 f"{stats['errors']} errors; {rate:.1f} ticks/s (of {config.rate_hz:g})"])
    srv.shutdown()
    session.stop()
    srv.server_close()
    thread.join(timeout=5)
    session.flush()
    for d in drips:
        d.close()
    files = recording.episode_files(session.record_dir)
    clients = {tuple(recording.load_episode(f).meta["input_clients"]) for f in files}
    print(f"{len(files)} recordings; their input clients: {sorted(clients)}")
    rows.append(["recordings", f"{len(files)}, inputs from {len(clients)} client set(s) (1: the driver's alone)"])
    append_results("teleop server under load", command_line(), markdown_table(["load", "what the server did"], rows),
                   "Every address is 127.0.0.1, so every connection counts against one client's bound "
                   f"({server.MAX_PER_CLIENT}); a newcomer takes the slot of the oldest unfinished request.")


if __name__ == "__main__":
    main()
