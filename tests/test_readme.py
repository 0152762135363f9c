"""The README's code runs as written, and its two commands are the ones CI and the hook check."""

import pathlib
import re

import jax
import numpy as np
import pytest

from arbjax import train

README = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()


BLOCKS = re.findall(r"```python\n(.*?)```", README, re.S)


def test_every_python_block_is_run_by_a_test():
    """Each ```python block of the README is one of the blocks the tests below run."""
    assert len(BLOCKS) == 2
    assert "arbjax.train(config" in BLOCKS[0] and "ddpg.make_train" in BLOCKS[1]


@pytest.mark.slow
def test_the_paper_task_example_trains_loads_and_evaluates(tmp_path, monkeypatch, capsys):
    """The README's first example, as written. Its run is test_train.py's TINY (the same
    config), so the two share their compiled programs through the session's cache."""
    monkeypatch.chdir(tmp_path)  # the example writes runs/readme where it runs
    scope: dict = {}
    exec(compile(BLOCKS[0], "README.md", "exec"), scope)  # noqa: S102 - our own documentation
    run, again, tables = scope["run"], scope["again"], scope["tables"]
    from tiny import TINY

    assert scope["config"] == train.parse_args(TINY)[0], "the example's run is no longer TINY's"
    assert run.episodes == again.episodes == 4
    assert run.methods == again.methods and "blend" in run.methods
    # The loaded actors are the trained ones, bit for bit.
    for a, b in zip(jax.tree_util.tree_leaves(run.actor_params), jax.tree_util.tree_leaves(again.actor_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    users = {r["user"] for r in tables.sound}
    assert len(tables.sound) == len(users) * len(run.methods) and all(0 <= r["success"] <= 1 for r in tables.sound)
    for name in ("table1_sound.md", "table1_paper.csv", "authority.png", "trajectories.png", "summary.json"):
        assert (tmp_path / "runs" / "readme" / "eval_validation" / name).is_file(), name
    assert "Linear blending" in capsys.readouterr().out


@pytest.mark.slow
def test_the_api_example_trains_on_its_own_environment(capsys):
    scope: dict = {}
    exec(compile(BLOCKS[1], "README.md", "exec"), scope)  # noqa: S102 - our own documentation
    returns = np.asarray(scope["metrics"]["episode_return"])
    assert returns.shape == (4, 30) and np.isfinite(returns).all()
    # Reaching 0 from |x| <= 1 at 0.2 a step: late episodes do better than the first ones.
    assert returns[:, -10:].mean() > returns[:, :5].mean()
    assert capsys.readouterr().out.strip()


def test_the_two_commands():
    assert 'pip install -e ".[test]" && python -m arbjax.train' in README
    assert "python -m pytest -q\n" in README
    ci = (pathlib.Path(__file__).resolve().parents[1] / ".ci" / "run").read_text()
    assert "python -m pytest -q" in ci
