"""`python -m arbjax.diagnostics`: phase statistics with known answers, and the command itself."""

import json
import subprocess
import sys

import numpy as np
import pytest

from arbjax import diagnostics, errors, evaluate


def test_phase_means_of_hand_made_episodes():
    # Episode 0 lives 10 steps, values = step index; episode 1 lives 5 steps, all ones.
    values = np.stack([np.arange(10.0), np.ones(10)])
    alive = np.stack([np.ones(10), np.r_[np.ones(5), np.zeros(5)]])
    got = diagnostics.phase_means(values, alive, phases=5)
    # Phases of episode 0: steps {0,1}, {2,3}, ...; of episode 1: one step each; pooled per phase.
    want = [(0 + 1 + 1) / 3, (2 + 3 + 1) / 3, (4 + 5 + 1) / 3, (6 + 7 + 1) / 3, (8 + 9 + 1) / 3]
    np.testing.assert_allclose(got, want)
    # A phase nobody reaches is NaN, not zero.
    assert np.isnan(diagnostics.phase_means(values[:1], np.zeros((1, 10)))).all()


def test_entropy_and_spread_golden():
    np.testing.assert_allclose(evaluate.score_entropy(np.full((1, 3), 1 / 3)), [1.0], atol=1e-6)
    assert float(evaluate.score_entropy(np.array([[1.0, 0.0, 0.0]]))[0]) < 1e-6
    sub = np.array([[[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]]])  # 90 degrees between the first two
    np.testing.assert_allclose(evaluate.subpolicy_spread(sub), [90.0], atol=1e-4)


@pytest.mark.slow
def test_task_diagnostics_command(tmp_path, capsys):
    out = tmp_path / "diag"
    assert diagnostics.main(["--episodes", "3", "--users", "straight,noisy_0.5", "--out", str(out)]) == 0
    summary = json.loads((out / "diagnostics.json").read_text())
    assert (out / "diagnostics.md").exists() and (out / "diagnostics.png").exists()
    rows = {(r["user"], r["method"]): r for r in summary["rows"]}
    assert set(rows) == {(u, m) for u in ("straight", "noisy_0.5") for m in ("direct", "blend")}
    direct = rows[("straight", "direct")]
    assert direct["dist_to_human"] < 1e-6  # Direct control executes a^H
    assert 0 <= direct["decision_fraction"] <= 1 and len(direct["decision_fraction_by_phase"]) == 5
    assert 0 <= direct["wrong_object"] <= 1 - direct["success"] + 1e-9  # a failure, never a success
    # Scores start uniform: the first phase's entropy is near 1.
    assert direct["score_entropy_by_phase"][0] > 0.8
    assert "Decision points" in capsys.readouterr().out
    assert diagnostics.main(["--users", "nobody"]) == 2


def test_compare_reads_each_runs_evaluation_folder(tmp_path):
    from arbjax.report import tables
    from arbjax.run import folder as runs
    from arbjax.run.program import TrainConfig

    def fake_run(name, success, folder="eval"):
        run = tmp_path / name
        (run / folder).mkdir(parents=True)
        runs.write_config(run, TrainConfig())
        rows = [{"user": u, "method": m, "success": success if m == "combined" else base, "success_ci95": 0.02,
                 "collision": 0.01, "decision_fraction": 0.2}
                for u in diagnostics.TABLE1_USERS for m, base in (("combined", 0), ("direct", 0.5), ("blend", 0.75))]
        tables.write_csv(rows, run / folder / "table1_sound.csv")
        return run

    a, b = fake_run("a", 0.9), fake_run("b", 0.8, folder="eval_validation")
    table = diagnostics.compare([a])
    assert "| a | 90.0 ± 2.0% / 1.0% |" in table and "| 20.0% | 50.0% | 75.0% |" in table
    assert "| b | 80.0 ± 2.0% / 1.0% |" in diagnostics.compare([b], "eval_validation")
    with pytest.raises(ValueError, match=r"b/eval/table1_sound.csv: missing"):
        diagnostics.compare([a, b])


def test_a_kills_temp_files_go_before_the_rollouts(tmp_path, monkeypatch):
    """A diagnostics.json a kill left half-written (its temp file) in --out is removed at the
    next start, before the rollouts, not after them."""
    out = errors.claim_output_folder(tmp_path / "diag", diagnostics.WRITER, "--out")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid no process has now
    stale = out / f".diagnostics.json.{dead.pid}.x1y2.tmp"
    stale.write_text("{half")

    def rollouts(*args, **kwargs):
        raise RuntimeError(f"rollouts started; the temp file {'is still there' if stale.exists() else 'is gone'}")

    monkeypatch.setattr(diagnostics.evaluate, "run_evaluation", rollouts)
    with pytest.raises(RuntimeError, match="the temp file is gone"):
        diagnostics.main(["--episodes", "1", "--users", "straight", "--out", str(out)])


def test_an_out_folder_it_cannot_write_is_refused_before_the_rollouts(tmp_path, monkeypatch, capsys):
    """--out in a folder this process may not write (as a user's read-only folder is; simulated,
    since root may write anywhere): one line and exit 2 at once, not a traceback after the rollouts."""
    real_access = errors.os.access
    locked = tmp_path / "locked"
    locked.mkdir()
    monkeypatch.setattr(errors.os, "access", lambda p, mode: False if str(p) == str(locked) else real_access(p, mode))
    monkeypatch.setattr(diagnostics.evaluate, "run_evaluation", lambda *a, **k: pytest.fail("rollouts started"))
    for out in (locked, locked / "diag"):
        assert diagnostics.main(["--episodes", "1", "--users", "straight", "--out", str(out)]) == 2
        assert capsys.readouterr().err == f"error: --out={out}: {locked} is not writable\n"
    assert list(locked.iterdir()) == []


def test_episodes_past_the_memory_and_a_run_that_is_no_folder_are_one_line(tmp_path, monkeypatch, capsys):
    """--episodes whose traces cannot fit, a --run that is a file or missing, a user named twice
    and a flag of --compare's without it are refused in one line naming the flag, before any
    rollout and before any folder is made."""
    monkeypatch.setattr(diagnostics.evaluate, "run_evaluation", lambda *a, **k: pytest.fail("rollouts started"))
    out = tmp_path / "diag"
    assert diagnostics.main(["--episodes", str(10**8), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --episodes=100000000: the evaluation's per-step traces need about ") and \
        err.count("\n") == 1, err
    (tmp_path / "afile").write_text("x")
    for run, words in ((tmp_path / "afile", "is a file, not a run folder"), (tmp_path / "none", "no such run folder")):
        assert diagnostics.main(["--run", str(run)]) == 2
        assert capsys.readouterr().err == f"error: --run={run}: {words}\n"
    for argv, words in ((["--users", "straight,straight"], "--users=straight,straight: names a user twice"),
                        (["--eval-dir", "eval_777"], "--eval-dir=eval_777: is for --compare"),
                        (["--subpolicy", str(tmp_path / "none")], f"--subpolicy={tmp_path / 'none'}: ")):
        assert diagnostics.main([*argv, "--out", str(out)]) == 2
        assert capsys.readouterr().err.startswith(f"error: {words}")
    assert not out.exists() and not (tmp_path / "none").exists()
