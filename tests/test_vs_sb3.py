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
    # Rendered from a saved run (`--rows-from`): that run's command chose the forms, not this one.
    assert vs_sb3._forms_note(runs, _args("auto"), saved=True).startswith(
        " arbjax's run program (as the saved run made it): one loop")
    assert vs_sb3._forms_note(runs[:1], _args("auto")) == ""  # SB3 rows only: nothing to name
    # The form survives the JSON round trip of --save-json / --rows-from.
    assert vs_sb3.Run.from_json(runs[3].to_json()).run_form == "two-loops"
    # A row without a form under `auto` is not named as either.
    assert "a form the record does not say (paper x12)" in vs_sb3._forms_note([_run("arbjax (JAX)", 12, None)],
                                                                              _args("auto"))


def test_a_saved_run_from_before_the_option_ran_two_loops():
    """`--rows-from` of a record written before `--run-form`: its rows get two loops, their form
    then; any other missing argument is named, not read as None."""
    saved = {name: 1 for name in vs_sb3._RUN_ARGS if name != "run_form"}
    args = vs_sb3.saved_run_args({"args": saved})
    assert args["run_form"] == "two-loops" and set(args) == set(vs_sb3._RUN_ARGS)
    assert vs_sb3.saved_run_args({"args": {**saved, "run_form": "auto"}})["run_form"] == "auto"
    old = [_run("arbjax (JAX)", 12, None)]  # an old record's rows carry no form: its args name it
    assert "a loop of their own, without updates (paper x12)" in vs_sb3._forms_note(old, _args(args["run_form"]))
    del saved["devices"]
    with pytest.raises(ValueError, match="devices"):
        vs_sb3.saved_run_args({"args": saved})


def test_each_form_reaches_the_run_as_its_start_episode():
    """Two loops are `ddpg.run_episodes` from a known start (0); one loop from none."""
    assert vs_sb3.start_episode("two-loops") == 0
    assert vs_sb3.start_episode("one-loop") is None
    for bad in ("auto", "two-loop"):
        with pytest.raises(ValueError, match=bad):
            vs_sb3.start_episode(bad)


def test_make_arbjax_runs_the_form_it_is_given(monkeypatch):
    """The MLP rows' run program passes its form's start to `ddpg.run_episodes`."""
    seen = []

    class Fns:
        init = staticmethod(lambda key: key)

        @staticmethod
        def run_episodes(state, num_episodes, start):
            seen.append((num_episodes, start))
            return state

    monkeypatch.setattr(vs_sb3.ddpg, "make_train_fns", lambda config, env, relabel: Fns)
    env = argparse.Namespace(env=argparse.Namespace(config=argparse.Namespace(episode_length=80)),
                             relabel=lambda variant: None, observation_size=17, action_size=2)
    args = argparse.Namespace(episodes=20, warmup_episodes=5, buffer_size=1000, batch_size=16, actor_lr=1e-3,
                              critic_lr=1e-3, gamma=0.95, tau=0.005, noise=0.1, unroll=1)
    for form in ("two-loops", "one-loop"):
        run = vs_sb3.make_arbjax(env, args, "mlp", form)[1]
        run(np.zeros(2, np.float32))
    assert seen == [(20, 0), (20, None)]


def test_an_sb3_run_leaves_no_log_folder(tmp_path, monkeypatch):
    """SB3's own logger makes an empty `SB3-<date>` folder in the temporary folder at each
    `learn()`; the benchmark gives its model a logger with no outputs instead."""
    pytest.importorskip("stable_baselines3")
    from arbjax.task import gym_adapter

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(vs_sb3.tempfile, "tempdir", None)  # gettempdir() reads TMPDIR afresh
    args = argparse.Namespace(torch_threads=1, actor_lr=1e-3, critic_lr=1e-3, buffer_size=100, batch_size=4,
                              tau=0.005, gamma=0.95, noise=0.1, eval_episodes=1, eval_seed=0)
    learn_s, updates, success = vs_sb3.run_sb3(gym_adapter.default_arb_env(), args, seed=0, total_steps=8,
                                               learning_starts=4)
    assert updates > 0 and 0.0 <= success <= 1.0
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith("SB3-")] == []  # (torch makes its own cache there)
