"""The user-facing error path shared by every command line of arbjax.

Everything a user can get wrong (a flag, a file, a folder, a size) raises `UsageError`, whose
message starts with what is wrong: the flag (`--buffer-size=...: ...`) or the file. `run_cli`
turns it into one line on stderr, `error: <message>`, and exit status 2. Any other exception
is a bug in arbjax and keeps its traceback.

`UsageError` is a `ValueError`, so library callers that catch `ValueError` keep working.

Outputs follow one rule: no command deletes, replaces or writes into anything it did not write.
Every folder arbjax writes holds a marker file, `.arbjax-output` (JSON: which command wrote it).
A command writes into a folder only if it is new, empty, marked as that command's, or unmarked
and an older arbjax output that the command's own `legacy` test recognises (written before
markers existed: a run folder whose `config.json` reads as a run, a folder holding only the
files that command writes). `--overwrite` deletes or replaces only a folder marked as that
command's (`check_overwrite`): what a folder's files look like never counts there. Where the
command says what it puts in its folder, `--overwrite` also refuses a folder that holds anything
else (`unowned`: a user's file, another command's output beside it). A scratch
name beside the user's (`RUN.replaced`) is the first free one (`RUN.replaced`, `RUN.replaced-2`,
...), claimed with an exclusive `mkdir` before anything moves there.
"""

from __future__ import annotations

import errno
import fnmatch
import json
import logging
import os
import pathlib
import re
import sys
import tempfile
import threading
from collections.abc import Callable, Iterable, Mapping

MARKER = ".arbjax-output"
# The temporary files arbjax's writers leave if killed mid-write (`write_atomic`'s, a recorded
# episode's, a dataset's), removed from a folder of arbjax's at the next start
# (`remove_stale_temps`). Their names carry the writer's pid (".NAME.PID.XXXX.tmp"): a file of a
# writer still running (another session recording into the same folder) is left alone.
TEMP_PATTERNS = (".*.tmp",)
_TEMP_PID = re.compile(r"\.(\d+)\.[^.]+\.tmp$")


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
    except OSError as err:
        if err.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        where = f"{err.filename}: " if err.filename else ""
        print(f"error: {where}no space left on the device (what was written before stays; free some and "
              "run the command again, a training with --resume)", file=sys.stderr)
        return 1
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


# The process's umask, read once at import (reading it means setting it, which another thread
# creating a file at that moment would see).
_UMASK = os.umask(0)
os.umask(_UMASK)


def write_atomic(path: pathlib.Path, data: bytes | str) -> None:
    """Writes `path` whole or not at all: a temporary file beside it, fsync, rename. The file gets
    the permissions a plain `open` would give it (0666 less the umask), not mkstemp's 0600."""
    path = pathlib.Path(path)
    raw = data.encode("utf-8") if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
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


def json_loads(text: str | bytes, **kwargs) -> object:
    """`json.loads`, where every way `text` fails to be JSON that Python can hold is a
    `json.JSONDecodeError`: also a nesting deeper than the interpreter's recursion allows, an
    integer of more digits than it converts, and an object that names a key twice (which
    `json.loads` would read as its last value, unseen; arbjax's writers name each key once)."""
    kwargs.setdefault("object_pairs_hook", _unique_keys)
    try:
        return json.loads(text, **kwargs)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", str(text[:0]), 0) from None
    except ValueError as err:  # int()'s digit limit, raised from inside the decoder
        raise json.JSONDecodeError(str(err), str(text[:0]), 0) from None


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    data = dict(pairs)
    if len(data) != len(pairs):
        seen: set[str] = set()
        twice = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise ValueError(f"the key {twice!r} is named twice in one object")
    return data


def quiet_orbax_logs(path: str | os.PathLike) -> None:
    """orbax's own log records of a failure at `path` dropped, and asyncio's of its tasks there
    (impure): a caller that raises that failure itself, as one error line, calls this before it
    reads or writes. orbax logs a failed write of its worker threads with `logging.exception`, a
    traceback, before the save raises it; asyncio logs each failed task it never awaited as "Task
    exception was never retrieved". Records that do not name `path` pass as before."""
    where = str(pathlib.Path(path).resolve())
    if not _QUIET_PATHS:
        for name in ("asyncio", "absl"):
            logging.getLogger(name).addFilter(_about_elsewhere)
    _QUIET_PATHS.add(where)


def quiet_failed_restore(path: str | os.PathLike) -> None:
    """Before orbax reads the checkpoint at `path`, or after it failed to write one (impure):
    what a failure's other reads or writes report is dropped (`quiet_orbax_logs`, and one more
    report). They are still in flight on tensorstore's threads when the first error ends
    orbax's event loop; each then completes into the closed loop, which Python reports as an
    unraisable `RuntimeError: Event loop is closed`, or tensorstore prints through
    `sys.excepthook` from its thread: tracebacks beside the command's one-line error. Only
    those go: the same error raised in the main thread, and every other one, is printed."""
    quiet_orbax_logs(path)
    if not _QUIET_UNRAISABLE:
        previous, printed = sys.unraisablehook, sys.excepthook
        closed = lambda value: type(value) is RuntimeError and str(value) == "Event loop is closed"  # noqa: E731
        sys.unraisablehook = lambda args: None if closed(args.exc_value) else previous(args)
        sys.excepthook = lambda kind, value, tb: None if (
            closed(value) and threading.current_thread() is not threading.main_thread()) else printed(kind, value, tb)
        _QUIET_UNRAISABLE.append(sys.unraisablehook)


_QUIET_PATHS: set[str] = set()
_QUIET_UNRAISABLE: list = []


def _about_elsewhere(record: logging.LogRecord) -> bool:
    message = record.getMessage()
    return not any(where in message for where in _QUIET_PATHS)


# ------------------------------------------------------------------ output folders
def marker(path: pathlib.Path) -> dict | None:
    """The marker of a folder arbjax wrote ({"written_by": command}), or None."""
    try:
        data = json_loads((pathlib.Path(path) / MARKER).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("written_by"), str) else None


def written_by(path: pathlib.Path) -> str | None:
    """The command whose marker `path` holds, or None."""
    found = marker(path)
    return None if found is None else found["written_by"]


def is_arbjax_output(path: pathlib.Path, legacy: Callable[[pathlib.Path], bool] | None = None,
                     writer: str | None = None) -> bool:
    """Whether `path` is a folder arbjax wrote (`writer` wrote, where given): marked, or unmarked
    and recognised by `legacy` (see the module)."""
    path = pathlib.Path(path)
    if not path.is_dir() or path.is_symlink():
        return False
    by = written_by(path)
    if by is not None:
        return writer is None or by == writer
    return legacy is not None and legacy(path)


def only_files(names: Iterable[str]) -> Callable[[pathlib.Path], bool]:
    """A `legacy` test: the folder holds nothing but these names (shell patterns) and arbjax's temp files."""
    patterns = (*names, *TEMP_PATTERNS)

    def test(path: pathlib.Path) -> bool:
        try:
            entries = [p.name for p in pathlib.Path(path).iterdir()]
        except OSError:
            return False
        return bool(entries) and all(any(fnmatch.fnmatchcase(n, p) for p in patterns) for n in entries)
    return test


def check_output_folder(path: pathlib.Path, flag: str, legacy: Callable[[pathlib.Path], bool] | None = None,
                        writer: str | None = None) -> None:
    """Before any work: UsageError naming `flag` unless arbjax (the command `writer`, where given)
    may write into `path` (new, empty, or its own) and can (`check_writable_folder`)."""
    path = pathlib.Path(path)
    check_writable_folder(path, flag)
    by = written_by(path) if path.is_dir() and not path.is_symlink() else None
    if by is not None and writer is not None and by != writer:
        raise UsageError(f"{flag}={path}: written by {by}, not {writer}; choose a new or empty folder")
    if path.is_symlink() or (path.is_dir() and any(path.iterdir()) and not is_arbjax_output(path, legacy, writer)):
        raise UsageError(f"{flag}={path}: holds files that arbjax did not write (no {MARKER} there); "
                         "choose a new or empty folder")


def unowned(path: pathlib.Path, own: Mapping[str, tuple[str, Mapping] | None]) -> list[str]:
    """The entries of the folder `path` (paths relative to it) that `own` does not name, nor its
    marker or arbjax's temp files name: what deleting `path` would lose that its writers did not
    write. `own` maps a shell pattern of an entry's name to None (an entry of the folder's own
    writer) or, for a subfolder that another command writes beside it, to that command's marker
    name and what it puts there, `(writer, own)`: such a subfolder counts only where it is
    marked as `writer`'s, and its entries are checked the same way."""
    path = pathlib.Path(path)
    found = []
    for entry in sorted(path.iterdir()):
        if entry.name == MARKER or any(fnmatch.fnmatchcase(entry.name, p) for p in TEMP_PATTERNS):
            continue
        match = next((v for k, v in own.items() if fnmatch.fnmatchcase(entry.name, k)), False)
        if match is None:
            continue
        if match and entry.is_dir() and not entry.is_symlink() and written_by(entry) == match[0]:
            found += [f"{entry.name}/{n}" for n in unowned(entry, match[1])]
        else:
            found.append(entry.name)
    return found


def check_overwrite(path: pathlib.Path, writer: str, flag: str = "--overwrite", detail: str = "",
                    own: Mapping[str, tuple[str, Mapping] | None] | None = None) -> None:
    """Before any work: UsageError naming `flag` unless `path` is absent or a folder marked as
    `writer`'s, the only folders `flag` may replace (`detail`: more on a folder without the marker),
    and, where `own` says what `writer` puts there (a folder `flag` replaces whole), holds
    nothing else (`unowned`) and is not the current folder or one holding it: `flag` deletes no
    file that another command or the user put in it."""
    path = pathlib.Path(path)
    end = f"; {flag} touches nothing there"
    if path.is_symlink():
        raise UsageError(f"{flag}: {path} is a link, not a folder arbjax wrote{end}")
    if own is not None and path.resolve() in (pathlib.Path.cwd(), *pathlib.Path.cwd().parents):
        raise UsageError(f"{flag}: {path} is the current folder or holds it{end}")
    if not path.exists():
        return
    if not path.is_dir():
        raise UsageError(f"{flag}: {path} is a file, not a folder{end}")
    by = written_by(path)
    if by is None:
        raise UsageError(f"{flag}: {path}: no {MARKER} marker{detail}, so not a folder arbjax wrote{end}")
    if by != writer:
        raise UsageError(f"{flag}: {path}: written by {by}, not {writer}{end}")
    extra = [] if own is None else unowned(path, own)
    if extra:
        named = ", ".join(extra[:5]) + (f" and {len(extra) - 5} more" if len(extra) > 5 else "")
        raise UsageError(f"{flag}: {path} holds what {writer} did not write there ({named}): move it out "
                         f"first{end}")


def claim_output_folder(path: pathlib.Path, writer: str, flag: str,
                        legacy: Callable[[pathlib.Path], bool] | None = None) -> pathlib.Path:
    """Makes `path` (checked as `check_output_folder` does) and marks it as `writer`'s output;
    removes the temp files a killed writer left there. Returns `path`."""
    path = pathlib.Path(path)
    check_output_folder(path, flag, legacy, writer)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:  # a place no folder can be made that access() passed (/proc, for root)
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            raise
        raise UsageError(f"{flag}={path}: cannot be made ({err.strerror})") from None
    if marker(path) is None:
        write_atomic(path / MARKER, json.dumps({"written_by": writer}) + "\n")
    remove_stale_temps(path)
    return path


def remove_stale_temps(path: pathlib.Path) -> list[pathlib.Path]:
    """Removes the temp files (`TEMP_PATTERNS`) that a kill left in `path`, a folder of arbjax's
    (marked; nothing is removed elsewhere), except those of a writer still running. Returns what
    was removed."""
    path = pathlib.Path(path)
    if marker(path) is None:
        return []
    removed = []
    for entry in path.iterdir():
        if any(fnmatch.fnmatchcase(entry.name, p) for p in TEMP_PATTERNS) and entry.is_file() \
                and not entry.is_symlink() and not _writer_alive(entry.name):
            entry.unlink(missing_ok=True)
            removed.append(entry)
    return removed


def _writer_alive(name: str) -> bool:
    """Whether the process named in a temp file's name (`_TEMP_PID`) is running."""
    found = _TEMP_PID.search(name)
    return found is not None and process_alive(int(found.group(1)))


def process_alive(pid: object) -> bool:
    """Whether `pid` (an integer; anything else is no process) names a running process."""
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):  # no such process (or no such pid at all)
        return False
    except PermissionError:  # another user's process
        return True
    return True


def free_name(path: pathlib.Path, suffix: str) -> pathlib.Path:
    """The first of `path+suffix`, `path+suffix-2`, ... that nothing holds (not even a broken link)."""
    path = pathlib.Path(path)
    n = 1
    while True:
        candidate = path.with_name(f"{path.name}{suffix}" + (f"-{n}" if n > 1 else ""))
        if not os.path.lexists(candidate):
            return candidate
        n += 1


def claim_free(path: pathlib.Path, suffix: str) -> pathlib.Path:
    """A new empty folder beside `path` under a free name (`free_name`), made with an exclusive
    `mkdir`: no other process's folder of that name is ever written into."""
    path = pathlib.Path(path)
    while True:
        target = free_name(path, suffix)
        try:
            os.mkdir(target)
        except FileExistsError:
            continue
        return target


def move_aside(path: pathlib.Path, suffix: str) -> pathlib.Path:
    """Renames the folder `path` to a free name beside it (`claim_free`) and returns that name."""
    target = claim_free(path, suffix)
    os.rename(path, target)  # onto the empty folder just made: fails rather than replace anything else
    return target
