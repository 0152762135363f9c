"""`python -m arbjax.teleop --run DIR`: drive the gripper from a browser with live arbitration.

Impure: loads the run, compiles and warms up the step, then serves the page until Ctrl-C or
SIGTERM (an episode in progress is then recorded as aborted).
"""

from __future__ import annotations

import argparse
import errno
import pathlib
import signal
import sys
import types

from arbjax import cli
from arbjax.errors import check_output_folder, run_cli
from arbjax.task.methods import METHODS
from arbjax.teleop.config import TeleopConfig
from arbjax.teleop.session import RECORDINGS


def parser() -> argparse.ArgumentParser:
    """The command line's flags, their defaults `TeleopConfig`'s."""
    d = TeleopConfig()
    parser = cli.ArgumentParser(prog="python -m arbjax.teleop", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--run", required=True, help="run folder written by python -m arbjax.train")
    parser.add_argument("--host", default=d.host, help="address to listen on (loopback by default)")
    parser.add_argument("--port", type=int, default=d.port, help="port (0: any free port)")
    parser.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                        help="a further host name the page is reached by (repeatable; with --host 0.0.0.0)")
    parser.add_argument("--rate", type=float, default=d.rate_hz, help="ticks per second (one env step each)")
    parser.add_argument("--method", default=d.method, choices=METHODS, help="assistance method at the start")
    parser.add_argument("--assign-goals", action="store_true", help="the page assigns every episode's goal")
    parser.add_argument("--record-dir", default=None, help="where episodes are recorded (default: RUN/teleop)")
    parser.add_argument("--seed", type=int, default=d.seed, help="scene seed")
    parser.add_argument("--actor-seed", default=d.actor_seed,
                        help="trained seed whose actors assist: 'best' (highest late return) or an index")
    parser.add_argument("--input-timeout", type=float, default=d.input_timeout_s,
                        help="seconds after which the last input counts as none")
    parser.add_argument("--token", default=None,
                        help="access secret every request must carry (default: none on loopback, else a new one, "
                             "printed in the URL)")
    return parser


def parse_args(argv: list[str] | None):
    args = parser().parse_args(argv)
    config = TeleopConfig(host=args.host, port=args.port, rate_hz=args.rate, method=args.method,
                          seed=args.seed, assign_goals=args.assign_goals, record_dir=args.record_dir,
                          actor_seed=args.actor_seed, input_timeout_s=args.input_timeout,
                          allow_hosts=tuple(args.allow_host), access_token=args.token)
    return args, config


def main(argv: list[str] | None = None) -> int:
    """The command: 0 once stopped, 2 with one line for bad input, 1 for a full disk (as every
    command of arbjax's, `errors.run_cli`)."""
    return run_cli(lambda: _serve(argv))


def _told(err: Exception) -> int:
    """2 after one line naming what `err` says, unless it is a full disk, raised for `run_cli`."""
    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        raise err
    print(f"error: {err}", file=sys.stderr)
    return 2


def _serve(argv: list[str] | None) -> int:
    from arbjax.teleop import server

    try:
        args, config = parse_args(argv)
        config.validate()
        # Before the run is loaded and the step compiled (Session makes and marks the folder).
        check_output_folder(pathlib.Path(config.record_dir or pathlib.Path(args.run) / "teleop"), "--record-dir",
                            RECORDINGS, "arbjax.teleop")
    except (ValueError, OSError) as err:
        return _told(err)
    if config.port:  # a port taken or not ours is told now, not after the run's load and compile
        try:
            server.TeleopServer((config.host, config.port), types.SimpleNamespace(config=config)).server_close()
        except OSError as err:
            print(f"error: --host={config.host} --port={config.port}: cannot listen there ({err.strerror or err})",
                  file=sys.stderr)
            return 2
    try:
        run = server.load_run(args.run, config.actor_seed)
        session = server.Session(run, config)
    except (ValueError, OSError) as err:
        return _told(err)
    try:
        httpd = server.make_server(session)
    except OSError as err:
        print(f"error: --host={config.host} --port={config.port}: cannot listen there ({err.strerror or err})",
              file=sys.stderr)
        return 2
    if httpd.access_token:
        print(f"listening on {config.host}: every request needs the access token in the URL below", file=sys.stderr)
    def interrupt(signum, frame):  # SIGTERM stops as Ctrl-C does: the episode in progress is kept
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    session.start()
    print(f"compiled and warmed up in {session.compile_s:.1f} s; recording to {session.record_dir}")
    print(f"serving {httpd.url} (Ctrl-C to stop)", flush=True)
    try:
        httpd.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        session.stop()
        httpd.server_close()
        print(f"stopped; {len(session.recordings)} episodes recorded in {session.record_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
