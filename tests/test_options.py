"""Each run option's default lives in one place, its TrainConfig field: every command's flags
are made from the fields, and a flag not given leaves the config's (or the preset's) value."""

import dataclasses

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from arbjax import cli, diagnostics, evaluate, train
from arbjax.errors import UsageError
from arbjax.run import options
from arbjax.run.program import DDPG_FLAGS, PRESETS, TrainConfig


def _dests(parser):
    return {a.dest: a for a in parser._actions}


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_train_without_flags_is_the_preset(preset):
    config, _ = train.parse_args(["--preset", preset])
    assert config == PRESETS[preset]


def test_no_flag_has_a_default_of_its_own():
    """Every option flag of train and diagnostics defaults to None: the config's value stands."""
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    for parser, own in ((train.parser(), ("preset",)), (diagnostics.parser(), ("seed", "episodes"))):
        for dest, action in _dests(parser).items():
            if (dest in fields and dest not in own) or dest.startswith("ddpg."):
                assert action.default is None, (parser.prog, dest, action.default)
    train_dests = _dests(train.parser())
    assert all("ddpg." + name in train_dests for name in DDPG_FLAGS)
    assert all(f in train_dests for f in fields - {"preset", "ddpg"})
    assert train_dests["preset"].default == TrainConfig().preset


def test_diagnostics_takes_the_task_options_with_the_configs_defaults():
    args = diagnostics.parser().parse_args([])
    assert options.config_from_flags(args, TrainConfig()) == TrainConfig()
    assert set(args.run_options) == set(options.TASK_OPTIONS) and not args.ddpg_options
    assert args.seed == 4321  # the diagnosed episodes' seed, diagnostics' own flag, not the run's
    args = diagnostics.parser().parse_args(["--scene", "tall", "--intent-beta", "3.5"])
    assert options.config_from_flags(args, TrainConfig()) == TrainConfig(scene="tall", intent_beta=3.5)


def test_evaluate_episodes_default_is_the_runs():
    args = evaluate_parser_args([])
    assert args.episodes is None  # the run's eval_episodes


def evaluate_parser_args(argv):
    import argparse

    captured = {}
    real = argparse.ArgumentParser.parse_args

    def grab(self, args=None, namespace=None):
        captured["args"] = real(self, ["--run", "R"] + list(args or []), namespace)
        raise SystemExit(0)

    argparse.ArgumentParser.parse_args = grab
    try:
        with pytest.raises(SystemExit):
            evaluate._main(argv)
    finally:
        argparse.ArgumentParser.parse_args = real
    return captured["args"]


def test_choices_come_from_the_fields():
    """A name outside a field's choices is refused, naming the flag, for every choice field."""
    for f in dataclasses.fields(TrainConfig):
        if f.metadata.get("choices") is not None:
            with pytest.raises(UsageError, match=f"^{options.flag_of(f.name)}='nope': "):
                TrainConfig(**{f.name: "nope"}).validate()
        if f.metadata.get("names") is not None:
            with pytest.raises(UsageError, match=f"^{options.flag_of(f.name)}="):
                TrainConfig(**{f.name: ("nope",)}).validate()


def test_comma_separated_names():
    config, _ = train.parse_args(["--variants", "env", "--train-users", "noisy_1.0,biased"])
    assert config.variants == ("env",) and config.train_users == ("noisy_1.0", "biased")


def test_ddpg_errors_name_the_flag():
    with pytest.raises(UsageError, match=r"^--buffer-size=10: must be >= --batch-size=64$"):
        train.parse_args(["--buffer-size", "10"])[0].validate()


def test_a_task_option_reaches_the_env_from_every_command():
    """`collision_reward`: one field of TrainConfig gives train and diagnostics their flag, the
    check, config.json, and the env's R_env."""
    from arbjax.run import folder as runs

    config, _ = train.parse_args(["--collision-reward", "-25"])
    assert config.collision_reward == -25.0 and config.env_config().reward_collision == -25.0
    assert TrainConfig().env_config().reward_collision == -10.0  # the paper's
    args = diagnostics.parser().parse_args(["--collision-reward", "-3"])
    assert options.config_from_flags(args, TrainConfig()).env_config().reward_collision == -3.0
    assert runs.config_from_json(runs.config_to_json(config)) == config
    with pytest.raises(UsageError, match="^--collision-reward=nan: "):
        TrainConfig(collision_reward=float("nan")).validate()


def test_the_other_commands_take_their_defaults_from_their_configs():
    """subpolicy's flags are SubPolicyConfig's defaults, rrt_dataset's scene the env's default,
    teleop's TeleopConfig's: none is written a second time."""
    from arbjax import env as env_lib
    from arbjax import subpolicy
    from arbjax.rrt_dataset import __main__ as rrt_cli
    from arbjax.subpolicy import __main__ as subpolicy_cli
    from arbjax.teleop import __main__ as teleop_cli
    from arbjax.teleop.config import TeleopConfig

    _, config = subpolicy_cli.parse_args(["--dataset", "d.npz", "--out", "o"])
    assert config == subpolicy.default_config()
    assert rrt_cli.parser().parse_args(["--out", "o"]).scene == env_lib.DEFAULT_SCENE == TrainConfig().scene
    teleop = {a.dest: a.default for a in teleop_cli.parser()._actions}
    defaults = TeleopConfig()
    for dest, field in (("host", "host"), ("port", "port"), ("rate", "rate_hz"), ("method", "method"),
                        ("seed", "seed"), ("actor_seed", "actor_seed"), ("input_timeout", "input_timeout_s")):
        assert teleop[dest] == getattr(defaults, field), dest


@given(st.floats(max_value=-1e-300, allow_nan=False, allow_infinity=False),
       st.sampled_from(["{!r}", "{:e}", "{:E}", "{:.3g}", "{:f}", "{:_}", "{:_.2f}"]))
@settings(max_examples=200, deadline=None)
def test_a_negative_number_in_any_of_floats_forms_is_a_flags_value(x, form):
    text = form.format(x)
    config, _ = train.parse_args(["--collision-reward", text, "--seeds", "1"])
    assert config.collision_reward == float(text) and config.seeds == 1


def test_negative_infinity_and_nan_reach_the_configs_check():
    """argparse alone reads `-1e3` and `-inf` as flags ("expected one argument"); arbjax's parser
    passes them to the config, whose check names the flag."""
    import argparse

    assert argparse.ArgumentParser()._negative_number_matcher.match("-1e3") is None  # argparse's own
    for text in ("-inf", "-Infinity", "-nan", "-INF"):
        config, _ = train.parse_args(["--collision-reward", text])
        with pytest.raises(UsageError, match=f"^--collision-reward={float(text)}: must be a finite number"):
            config.validate()
    for not_a_number in ("-x", "-1e", "-e3", "-1.2.3", "-infx", "--1", "-1__0", "-_1", "-1_"):
        assert not cli.NEGATIVE_NUMBER.match(not_a_number), not_a_number
    with pytest.raises(SystemExit):
        train.parse_args(["--collision-reward", "-x"])  # a flag: "expected one argument"


def test_every_command_builds_arbjaxs_parser():
    """Every command line of arbjax reads negative numbers the same way: each builds
    `cli.ArgumentParser`, none argparse's own."""
    import pathlib

    from arbjax.rrt_dataset import __main__ as rrt_cli
    from arbjax.teleop import __main__ as teleop_cli

    for parser in (train.parser(), evaluate.parser(), diagnostics.parser(), rrt_cli.parser(), teleop_cli.parser()):
        assert isinstance(parser, cli.ArgumentParser), parser.prog
    package = pathlib.Path(cli.__file__).parent
    built = [str(p.relative_to(package)) for p in sorted(package.rglob("*.py"))
             if "argparse.ArgumentParser(" in p.read_text(encoding="utf-8")]
    assert built == [], built
    args = diagnostics.parser().parse_args(["--wrong-object-reward", "-2.5E-1"])
    assert args.wrong_object_reward == -0.25


@pytest.mark.parametrize("call, words", [
    (lambda a: a.train(None), "config=None: must be a TrainConfig"),
    (lambda a: a.train({"seeds": 2}), "config={'seeds': 2}: must be a TrainConfig"),
    (lambda a: a.train(a.PRESETS["cpu"], 5), "run=5: must be a folder's path"),
    (lambda a: a.train(a.PRESETS["cpu"], "R", progress="yes"), "progress='yes': must be True, False (or None) or a callable"),
    (lambda a: a.train(a.PRESETS["cpu"], "R", resume="no"), "resume='no': must be True or False"),
    (lambda a: a.train(a.PRESETS["cpu"], "R", meanwhile=3), "meanwhile=3: must be a callable or None"),
    (lambda a: a.train(a.PRESETS["cpu"].replace(subpolicy=5), "R"), "--subpolicy=5: must be a folder's path"),
    (lambda a: a.load_run(123), "path=123: must be a run folder's path"),
    (lambda a: a.load_run(None), "path=None: must be a run folder's path"),
    (lambda a: a.load_run(b"R"), "path=b'R': must be a run folder's path"),
    (lambda a: a.evaluate("R"), "run='R': must be a Run (from arbjax.train or arbjax.load_run(folder))"),
])
def test_the_librarys_arguments_of_the_wrong_type_are_named(tmp_path, monkeypatch, call, words):
    """train, load_run and evaluate from Python: an argument of the wrong type is a UsageError
    (a ValueError) naming it, before any folder is made; a wrong `progress` used to fail after
    the first chunk, its run half-written."""
    import arbjax

    monkeypatch.chdir(tmp_path)
    with pytest.raises(UsageError) as err:
        call(arbjax)
    assert str(err.value).startswith(words), err.value
    assert list(tmp_path.iterdir()) == []


def test_a_runs_actor_takes_a_variant_it_trained_and_an_integer_seed():
    import numpy as np

    from arbjax.run import loading
    from arbjax.run.program import PRESETS

    config = PRESETS["cpu"]  # 2 seeds x 2 variants
    run = loading.Run(None, config, {"w": np.arange(4.0)}, 0, None)
    assert float(run.actor("env", 1)["w"]) == 3.0 and float(run.actor("combined", np.int64(0))["w"]) == 0.0
    for variant, seed, words in (("combined", "0", "seed='0': must be an integer in [0, 2)"),
                                 ("combined", 0.5, "seed=0.5: must be an integer in [0, 2)"),
                                 ("combined", 2, "seed=2: must be an integer in [0, 2)"),
                                 (0, 0, "variant=0: the run trained ('combined', 'env')")):
        with pytest.raises(UsageError) as err:
            run.actor(variant, seed)
        assert str(err.value).startswith(words), err.value
