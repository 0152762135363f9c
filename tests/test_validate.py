"""`arbjax._validate`: one helper checks every config, and every error reads the same way."""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import ddpg, subpolicy, vonmises
from arbjax import env as env_lib
from arbjax._validate import Fields, describe
from arbjax.errors import UsageError
from arbjax.rrt_dataset.config import DatasetConfig
from arbjax.run.program import TrainConfig
from arbjax.task import intent, learning, users
from arbjax.teleop.session import TeleopConfig


@dataclasses.dataclass
class Probe:
    rate: object = 1.0
    count: object = 3
    widths: object = (8, 8)
    span: object = (0.0, 1.0)
    kind: object = "a"


@pytest.mark.parametrize(
    "args, words",
    [((0, 1, False, False), "in [0, 1]"), ((0, 1, True, False), "in (0, 1]"),
     ((0, 0.5, True, True), "in (0, 0.5)"), ((0,), ">= 0"), ((0, np.inf, True), "> 0"),
     ((-np.inf, 2.0), "<= 2"), ((), "")],
)
def test_describe_reads_the_interval(args, words):
    assert describe(*args) == words


@pytest.mark.parametrize(
    "field, value, call, message",
    [
        ("rate", -1.0, lambda c: c.number("rate", low=0, open_low=True), "Probe.rate=-1.0: must be a finite number > 0"),
        ("rate", np.inf, lambda c: c.number("rate"), "Probe.rate=inf: must be a finite number"),
        ("rate", True, lambda c: c.number("rate"), "Probe.rate=True: must be a finite number"),
        ("rate", "1", lambda c: c.number("rate"), "Probe.rate='1': must be a finite number"),
        ("rate", 10**400, lambda c: c.number("rate"), "Probe.rate=1000"),  # past float64: no OverflowError
        ("rate", np.array([0.5, 2.0]), lambda c: c.number("rate", low=0, high=1),
         "Probe.rate=array([0.5, 2. ]): must be a finite number in [0, 1]"),
        ("rate", np.array([0.5]), lambda c: c.number("rate", scalar=True), "Probe.rate=array([0.5])"),
        ("count", 2.0, lambda c: c.integer("count"), "Probe.count=2.0: must be an integer >= 1"),
        ("count", False, lambda c: c.integer("count", low=0), "Probe.count=False: must be an integer >= 0"),
        ("count", 9, lambda c: c.integer("count", high=8), "Probe.count=9: must be an integer in [1, 8]"),
        ("widths", (8, 0), lambda c: c.integers("widths"), "Probe.widths=(8, 0): must be a tuple of integers >= 1"),
        ("widths", (), lambda c: c.integers("widths", nonempty=True), "Probe.widths=(): must be a non-empty tuple"),
        ("span", (1.0, 0.0), lambda c: c.pair("span"), "Probe.span=(1.0, 0.0): must be a finite (low, high) pair"),
        ("span", None, lambda c: c.pair("span"), "Probe.span=None: must be a finite"),
        ("kind", "b", lambda c: c.choice("kind", ("a", "c")), "Probe.kind='b': choose from ('a', 'c')"),
        ("kind", ["a"], lambda c: c.choice("kind", ("a",)), "Probe.kind=['a']: choose from"),
        ("kind", ("a", "x"), lambda c: c.names("kind", ("a", "c"), "kind"), "Probe.kind=a,x: choose from ('a', 'c')"),
        ("kind", (), lambda c: c.names("kind", ("a",), "kind"), "Probe.kind=: choose from ('a',)"),
        ("kind", ("a", "a"), lambda c: c.names("kind", ("a",), "kind"), "Probe.kind=a,a: names a kind twice"),
        ("kind", 5, lambda c: c.names("kind", ("a",), "kind"), "Probe.kind=5: choose from ('a',)"),
    ],
)
def test_a_bad_field_is_named_with_its_value(field, value, call, message):
    check = Fields(Probe(**{field: value}))
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        call(check)


def test_good_fields_pass():
    check = Fields(Probe())
    check.number("rate", low=0, high=1)
    check.number("rate", "count", low=1)
    check.integer("count", low=3, high=3)
    check.integers("widths", nonempty=True)
    check.pair("span")
    Fields(Probe(span=None)).pair("span", optional=True)
    check.choice("kind", ("a",))
    Fields(Probe(kind=("c", "a"))).names("kind", ("a", "c"), "kind")
    check.number("widths", low=8, high=8)  # a tuple is an array: every element checked


def test_flags_name_a_command_lines_fields():
    check = Fields(Probe(rate=-1.0, count=0), "--", error=UsageError, flags={"rate": "--speed"})
    with pytest.raises(UsageError, match=r"^--speed=-1.0: "):
        check.number("rate", low=0)
    with pytest.raises(UsageError, match=r"^--count=0: "):
        check.integer("count")
    with pytest.raises(UsageError, match=r"^--kind='a,b': names one twice$"):
        check.fail("kind", "names one twice", shown="'a,b'")


def test_tracers_and_placeholders_pass_and_arrays_are_checked_whole():
    @jax.jit
    def scaled(noise):
        return users.UserConfig(noise=noise).noise * 2.0  # built under tracing: a tracer passes

    assert float(scaled(jnp.float32(0.5))) == 1.0
    # Tree utilities unflatten with placeholders (None, object()) that are not numbers.
    config = users.UserConfig()
    jax.tree.map(lambda _: None, config)
    jax.tree.map(lambda _: object(), config)
    assert jax.vmap(lambda c: c.noise)(jax.tree.map(lambda x: jnp.stack([x, x]), config)).shape == (2,)
    # A config that is no pytree checks every element of a stacked field, and a non-number.
    with pytest.raises(ValueError, match=r"DDPGConfig\.gamma=array"):
        ddpg.default_config().replace(gamma=np.array([0.9, 1.5])).validate()
    with pytest.raises(ValueError, match=r"DDPGConfig\.gamma=None"):
        ddpg.default_config().replace(gamma=None).validate()


# One bad field of every config: the error starts with "<owner>.<field>=<value>: ".
BAD = [
    (lambda: ddpg.default_config().replace(tau=0.0).validate(), "DDPGConfig.tau=0.0: "),
    (lambda: env_lib.default_config().replace(episode_length=-5).validate(), "EnvConfig.episode_length=-5: "),
    (lambda: env_lib.default_config().replace(goal_y_span=(0.0, np.nan)).validate(), "EnvConfig.goal_y_span=(0.0, nan): "),
    (lambda: intent.IntentConfig(beta=-1.0), "IntentConfig.beta=-1.0: "),
    (lambda: users.UserConfig(lag_prob=1.5), "UserConfig.lag_prob=1.5: "),
    (lambda: vonmises.VonMisesConfig(method="shape"), "VonMisesConfig.method='shape': "),
    (lambda: learning.PretrainConfig(robot_share=2.0).validate(), "PretrainConfig.robot_share=2.0: "),
    (lambda: subpolicy.SubPolicyConfig(hidden=()).validate(), "SubPolicyConfig.hidden=(): "),
    (lambda: DatasetConfig(damping_up=1.0).validate(), "DatasetConfig.damping_up=1.0: "),
    (lambda: TeleopConfig(rate_hz=5.0).validate(), "--rate=5.0: "),
    (lambda: TeleopConfig(end_pause_s=-1.0).validate(), "end_pause_s=-1.0: "),
    (lambda: TrainConfig(seeds=0).validate(), "--seeds=0: "),
    (lambda: TrainConfig(intent_beta=np.array([1.0, 2.0])).validate(), "--intent-beta=array([1., 2.]): "),
    (lambda: TrainConfig(ddpg=TrainConfig().ddpg.replace(actor_lr=-1.0)).validate(), "--actor-lr=-1.0: "),
]


@pytest.mark.parametrize("make, start", BAD, ids=[s.split("=")[0] for _, s in BAD])
def test_every_config_names_its_bad_field_the_same_way(make, start):
    with pytest.raises(ValueError, match="^" + re.escape(start)):
        make()
