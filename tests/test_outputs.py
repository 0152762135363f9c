"""The output rule (`arbjax.errors`): arbjax writes into, replaces or deletes only folders it wrote."""

import json
import os
import pathlib
import subprocess
import sys
import threading
import types

import pytest

from arbjax import errors
from arbjax.errors import UsageError


def test_a_folder_that_cannot_be_made_is_named_by_its_flag(tmp_path, monkeypatch):
    """A place where mkdir fails although access() passed it (/proc for root): one UsageError
    naming the flag, not the OSError; a full disk stays the disk-full error."""
    import errno

    def refuse(self, *args, **kwargs):
        raise OSError(errno.ENOENT if self.name == "x" else errno.ENOSPC, "refused", str(self))

    monkeypatch.setattr(pathlib.Path, "mkdir", refuse)
    with pytest.raises(errors.UsageError, match=rf"^--out={tmp_path / 'x'}: cannot be made \(refused\)$"):
        errors.claim_output_folder(tmp_path / "x", "arbjax.test", "--out")
    with pytest.raises(OSError) as err:
        errors.claim_output_folder(tmp_path / "full", "arbjax.test", "--out")
    assert err.value.errno == errno.ENOSPC and not isinstance(err.value, errors.UsageError)


def test_a_new_or_empty_folder_is_claimed_and_marked(tmp_path):
    out = errors.claim_output_folder(tmp_path / "a" / "b", "arbjax.test", "--out")
    assert errors.marker(out) == {"written_by": "arbjax.test"}
    (tmp_path / "empty").mkdir()
    assert errors.is_arbjax_output(errors.claim_output_folder(tmp_path / "empty", "arbjax.test", "--out"))
    errors.check_output_folder(out, "--out")  # marked: arbjax may write there again


def test_a_folder_of_the_users_is_refused_and_untouched(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    for check in (lambda: errors.check_output_folder(mine, "--out"),
                  lambda: errors.claim_output_folder(mine, "arbjax.test", "--out")):
        with pytest.raises(UsageError, match=r"^--out=.*mine: holds files that arbjax did not write"):
            check()
    assert sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="is a file, not a folder"):
        errors.check_output_folder(tmp_path / "file" / "out", "--out")
    os.symlink(mine, tmp_path / "link")
    with pytest.raises(UsageError, match="holds files that arbjax did not write"):
        errors.check_output_folder(tmp_path / "link", "--out")


def test_an_older_arbjax_output_is_recognised_by_its_files_alone(tmp_path):
    old = tmp_path / "eval"
    old.mkdir()
    (old / "table1_sound.md").write_text("x")
    legacy = errors.only_files(("table1_*", "summary.json"))
    assert errors.is_arbjax_output(old, legacy)
    errors.claim_output_folder(old, "arbjax.evaluate", "--out", legacy)
    assert errors.marker(old)["written_by"] == "arbjax.evaluate"
    (tmp_path / "mixed").mkdir()
    (tmp_path / "mixed" / "table1_sound.md").write_text("x")
    (tmp_path / "mixed" / "notes.txt").write_text("mine")
    assert not errors.is_arbjax_output(tmp_path / "mixed", legacy)


def test_scratch_names_are_free_and_claimed(tmp_path):
    run = tmp_path / "R"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (tmp_path / "R.replaced").mkdir()
    (tmp_path / "R.replaced" / "thesis.tex").write_text("mine")
    os.symlink(tmp_path / "nowhere", tmp_path / "R.replaced-2")  # a broken link holds its name too
    assert errors.free_name(run, ".replaced") == tmp_path / "R.replaced-3"
    aside = errors.move_aside(run, ".replaced")
    assert aside == tmp_path / "R.replaced-3" and (aside / "config.json").exists() and not run.exists()
    assert (tmp_path / "R.replaced" / "thesis.tex").read_text() == "mine"


def test_a_kills_temp_files_go_at_the_next_start_only_in_arbjaxs_folders(tmp_path):
    """A killed writer's temp files go; a running writer's (another session's) and the user's stay."""
    out = errors.claim_output_folder(tmp_path / "out", "arbjax.test", "--out")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid no process has now
    live = f".episode.{os.getpid()}.7.tmp"
    for name in (f".episode.{dead.pid}.456.tmp", f".config.json.{dead.pid}.k2j3.tmp", ".config.json.abc.tmp", live,
                 "keep.tmp", "episode_00000.npz"):
        (out / name).write_text("x")
    errors.claim_output_folder(out, "arbjax.test", "--out")
    assert sorted(p.name for p in out.iterdir()) == sorted([errors.MARKER, live, "episode_00000.npz", "keep.tmp"])
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / ".draft.tmp").write_text("mine")
    assert errors.remove_stale_temps(mine) == [] and (mine / ".draft.tmp").exists()
    assert json.loads((out / errors.MARKER).read_text()) == {"written_by": "arbjax.test"}


def test_a_folder_another_command_wrote_is_not_written_into(tmp_path):
    """A marker names its writer: a folder one command wrote (a run) is not another's output
    folder (a diagnostics --out, a sub-policy --out), and --overwrite replaces only the same
    command's folder."""
    run = errors.claim_output_folder(tmp_path / "run", "arbjax.train", "--run")
    (run / "config.json").write_text("{}")
    before = sorted(p.name for p in run.iterdir())
    for check in (lambda: errors.check_output_folder(run, "--out", writer="arbjax.diagnostics"),
                  lambda: errors.claim_output_folder(run, "arbjax.diagnostics", "--out")):
        with pytest.raises(UsageError, match=r"^--out=.*run: written by arbjax.train, not arbjax.diagnostics"):
            check()
    with pytest.raises(UsageError, match=r"^--overwrite: .*run: written by arbjax.train, not arbjax.subpolicy"):
        errors.check_overwrite(run, "arbjax.subpolicy")
    errors.check_overwrite(run, "arbjax.train")
    errors.claim_output_folder(run, "arbjax.train", "--run")  # its own writer writes there again
    assert sorted(p.name for p in run.iterdir()) == before and errors.marker(run)["written_by"] == "arbjax.train"


def test_what_a_run_holds_beside_its_own_files_is_named(tmp_path):
    """`unowned` names what the run's writers did not write: a user's file, another command's
    folder (the teleop page's recordings), a file in the run's own eval folder, an eval folder
    another command marked; the run's files, its eval and diagnostics folders' files, the marker
    and arbjax's temp files are the run's."""
    from arbjax.run.folder import RUN_ENTRIES

    run = errors.claim_output_folder(tmp_path / "run", "arbjax.train", "--run")
    for name in ("config.json", "metrics.jsonl", "training_curves.png", ".config.json.123.abc.tmp"):
        (run / name).write_text("x")
    (run / "checkpoints" / "000002").mkdir(parents=True)
    (run / "checkpoints" / "000002" / "anything").write_text("x")
    errors.claim_output_folder(run / "eval", "arbjax.evaluate", "--out")
    (run / "eval" / "table1_sound.md").write_text("x")
    errors.claim_output_folder(run / "diagnostics", "arbjax.diagnostics", "--out")
    (run / "diagnostics" / "diagnostics.json").write_text("x")
    assert errors.unowned(run, RUN_ENTRIES) == []
    errors.check_overwrite(run, "arbjax.train", own=RUN_ENTRIES)
    (run / "eval" / "notes.txt").write_text("mine")
    (run / "thesis.tex").write_text("mine")
    errors.claim_output_folder(run / "teleop", "arbjax.teleop", "--record-dir")
    errors.write_atomic(run / "diagnostics" / errors.MARKER, json.dumps({"written_by": "arbjax.teleop"}))
    assert errors.unowned(run, RUN_ENTRIES) == ["diagnostics", "eval/notes.txt", "teleop", "thesis.tex"]
    with pytest.raises(UsageError, match=r"^--overwrite: .*run holds what arbjax.train did not write there "
                                         r"\(diagnostics, eval/notes.txt, teleop, thesis.tex\): move it out first"):
        errors.check_overwrite(run, "arbjax.train", own=RUN_ENTRIES)


def test_overwrite_needs_the_marker_even_where_the_files_look_like_arbjaxs(tmp_path):
    """An unmarked folder is written into where its files are all an older arbjax's (`legacy`),
    but never replaced: --overwrite deletes only what the marker says arbjax wrote."""
    old = tmp_path / "eval"
    old.mkdir()
    (old / "table1_sound.md").write_text("x")
    with pytest.raises(UsageError, match=r"^--overwrite: .*eval: no \.arbjax-output marker"):
        errors.check_overwrite(old, "arbjax.evaluate")
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="is a file, not a folder"):
        errors.check_overwrite(tmp_path / "file", "arbjax.evaluate")
    os.symlink(errors.claim_output_folder(tmp_path / "mine", "arbjax.evaluate", "--out"), tmp_path / "link")
    with pytest.raises(UsageError, match="is a link"):
        errors.check_overwrite(tmp_path / "link", "arbjax.evaluate")
    assert sorted(p.name for p in old.iterdir()) == ["table1_sound.md"]


def test_a_failed_restores_reports_into_a_closed_event_loop_are_dropped(tmp_path, monkeypatch):
    """orbax's reads in flight on tensorstore's threads report `RuntimeError: Event loop is
    closed` once the first error has ended its loop, as unraisable exceptions or through
    sys.excepthook from its thread; after `quiet_failed_restore` (called before each checkpoint
    read) those go, and every other exception reaches the hook it reached before."""
    reached = []
    monkeypatch.setattr(errors, "_QUIET_UNRAISABLE", [])
    monkeypatch.setattr(sys, "unraisablehook", lambda args: reached.append(("unraisable", str(args.exc_value))))
    monkeypatch.setattr(sys, "excepthook", lambda kind, value, tb: reached.append(("excepthook", str(value))))
    errors.quiet_failed_restore(tmp_path / "checkpoint")
    for value in (RuntimeError("Event loop is closed"), RuntimeError("something else")):
        worker = threading.Thread(target=sys.excepthook, args=(type(value), value, None))  # tensorstore's thread
        worker.start()
        worker.join()
        sys.unraisablehook(types.SimpleNamespace(exc_type=type(value), exc_value=value, exc_traceback=None,
                                                 err_msg=None, object=None))
    assert reached == [("excepthook", "something else"), ("unraisable", "something else")]
    # The same error raised in the main thread (the program's own, uncaught) is printed.
    sys.excepthook(RuntimeError, RuntimeError("Event loop is closed"), None)
    assert reached[-1] == ("excepthook", "Event loop is closed")
