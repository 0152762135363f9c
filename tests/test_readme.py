"""The README's code runs as written, and its two commands are the ones CI and the hook check."""

import pathlib
import re

import numpy as np
import pytest

README = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()


@pytest.mark.slow
def test_the_api_example_trains_on_its_own_environment(capsys):
    section = README.split("## Your own environment", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)  # noqa: S102 - our own documentation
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
