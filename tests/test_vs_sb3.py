"""benchmarks/vs_sb3.py's choice of run program (`--run-form`), and the notes that name it.

The two forms train alike (tests/test_ddpg.py pins a known start against the masked run); what
is pinned here is which one each row gets: two loops only on a CPU with several seeds.
"""

import argparse
import pathlib
import sys

import jax
import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import vs_sb3  # noqa: E402


def _args(form):
    return argparse.Namespace(run_form=form)


@pytest.mark.parametrize("form", ["two-loops", "one-loop"])
def test_an_explicit_form_is_kept(form, monkeypatch):
    for backend in ("cpu", "gpu"):
        monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
        assert [vs_sb3.run_form(_args(form), seeds) for seeds in (1, 12)] == [form, form]


def test_auto_takes_two_loops_only_on_a_cpu_with_several_seeds(monkeypatch):
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert [vs_sb3.run_form(_args("auto"), seeds) for seeds in (1, 2, 12)] == ["one-loop", "two-loops", "two-loops"]
    for backend in ("gpu", "tpu"):
        monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
        assert [vs_sb3.run_form(_args("auto"), seeds) for seeds in (1, 12)] == ["one-loop", "one-loop"]


def _run(name, seeds, form):
    one = np.ones(seeds)
    return vs_sb3.Run(name, "paper", seeds, one, one, 1.0, 0.1, 1.0, one, run_form=form)


def test_the_notes_name_each_rows_form():
    runs = [vs_sb3.Run("SB3 DDPG (PyTorch, CPU)", "MLP", 1, np.ones(1), np.ones(1), None, None, 4.0, np.ones(1)),
            _run("arbjax (JAX)", 1, "one-loop"), _run("arbjax (JAX), warm", 1, "one-loop"),
            _run("arbjax (JAX)", 12, "two-loops"), _run("arbjax (JAX), warm", 12, "two-loops")]
    note = vs_sb3._forms_note(runs, _args("auto"))
    assert note == (" arbjax's run program (`--run-form auto`): one loop, the warm-up's updates computed and "
                    "masked (paper x1); the warm-up episodes a loop of their own, without updates (paper x12).")
    # A saved run from before the option has no form on its rows: its args' (two loops) names them.
    old = [_run("arbjax (JAX)", 12, None)]
    assert "a loop of their own, without updates (paper x12)" in vs_sb3._forms_note(old, _args("two-loops"))
    assert vs_sb3._forms_note(runs[:1], _args("auto")) == ""  # SB3 rows only: nothing to name
    # The form survives the JSON round trip of --save-json / --rows-from.
    assert vs_sb3.Run.from_json(runs[3].to_json()).run_form == "two-loops"
