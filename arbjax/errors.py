"""The user-facing error path shared by every command line of arbjax.

Everything a user can get wrong (a flag, a file, a folder, a size) raises `UsageError`, whose
message starts with what is wrong: the flag (`--buffer-size=...: ...`) or the file. `run_cli`
turns it into one line on stderr, `error: <message>`, and exit status 2. Any other exception
is a bug in arbjax and keeps its traceback.

`UsageError` is a `ValueError`, so library callers that catch `ValueError` keep working.
"""

from __future__ import annotations

import os
import pathlib
import sys
import tempfile
from collections.abc import Callable


class UsageError(ValueError):
    """Bad input from the user: a flag, a file or a folder, named at the start of the message."""


def run_cli(main: Callable[[], int | None]) -> int:
    """Runs a command's body: its exit status, or 2 with one line for a `UsageError` (also for a
    ValueError raised by a config's own validation, which names its field)."""
    try:
        return int(main() or 0)
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def check_writable_folder(path: pathlib.Path, flag: str) -> None:
    """UsageError naming `flag` unless `path` is, or can be made as, a writable folder.

    Nothing is created: the nearest existing ancestor must be a folder this process may write
    in, and `path` itself, where it exists, a writable folder.
    """
    path = pathlib.Path(path)
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise UsageError(f"{flag}={path}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UsageError(f"{flag}={path}: {probe} is not writable")


def write_atomic(path: pathlib.Path, data: bytes | str) -> None:
    """Writes `path` whole or not at all: a temporary file beside it, fsync, rename."""
    path = pathlib.Path(path)
    raw = data.encode("utf-8") if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    try:  # the rename itself is durable once the folder is synced
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


class WithoutLines:
    """A text stream that writes to `out` every whole line except those that start with one of
    `prefixes` (`close()` writes an unfinished last line)."""

    def __init__(self, out, prefixes: tuple[str, ...]):
        self._out, self._prefixes, self._line = out, prefixes, ""

    def write(self, text: str) -> int:
        self._line += text
        *lines, self._line = self._line.split("\n")
        for line in lines:
            if not line.startswith(self._prefixes):
                self._out.write(line + "\n")
        return len(text)

    def close(self) -> None:
        if self._line and not self._line.startswith(self._prefixes):
            self._out.write(self._line)
        self._line = ""

    def __getattr__(self, name):
        return getattr(self._out, name)
