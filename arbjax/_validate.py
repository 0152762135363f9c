"""The one way arbjax checks a config's fields.

Every config's `validate` (or `__post_init__`) checks its fields through `Fields`, so every
error names the field and its value the same way, before anything is traced:

    EnvConfig.dt=0.0: must be a finite number > 0
    --chunk=7: must divide --episodes=100          (a command line's config names its flags)

    check = Fields(self)                       # errors name "EnvConfig.<field>"
    check.number("dt", "max_speed", low=0, open_low=True)
    check.integer("episode_length", low=1)
    check.choice("method", METHODS)
    check.pair("goal_x_range")
    check.fail("buffer_size", f"must be >= batch_size={self.batch_size}")

A file's reader names its keys and shows their JSON (`where`, the file; `owner=""`, bare keys):

    runs/r/config.json: seeds="twelve": must be an integer
    check = Fields(raw, "", where="runs/r/config.json", error=UsageError)
    check.types(typing.get_type_hints(TrainConfig))   # int, float, str, None, tuple[X, ...] fields
"""

from __future__ import annotations

import json
import math
import numbers
import types
import typing
from collections.abc import Iterable
from typing import Any, NoReturn

import jax
import numpy as np

FLOAT32_MAX = float(np.finfo(np.float32).max)  # past it a config's number is inf in the programs


def describe(low: float = -math.inf, high: float = math.inf, open_low: bool = False,
             open_high: bool = False) -> str:
    """The interval in words: "> 0", ">= 0", "in (0, 1]", ... ("" for the whole line)."""
    if high == math.inf:
        return "" if low == -math.inf else f"{'>' if open_low else '>='} {_bound(low)}"
    if low == -math.inf:
        return f"{'<' if open_high else '<='} {_bound(high)}"
    return f"in {'(' if open_low else '['}{_bound(low)}, {_bound(high)}{')' if open_high else ']'}"


def _bound(x: float) -> str:
    """An interval's end: an integer in full ("2147483647"), any other number as "%g" does."""
    return str(x) if is_int(x) else f"{x:g}"


def within(x: Any, low: float, high: float, open_low: bool, open_high: bool) -> Any:
    above = (x > low) if open_low else (x >= low)
    below = (x < high) if open_high else (x <= high)
    return above & below


def is_int(value: Any) -> bool:
    """A Python or NumPy integer, not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


class Fields:
    """Checks the fields of one config, raising `error` that names the first bad one.

    Args:
      config: the config; each check reads its fields by name.
      owner: how errors name the config: "EnvConfig" gives "EnvConfig.dt=..."; "--" gives a
        command line's flags, "--max-speed=..." for the field `max_speed`. Default: the
        config's class name.
      error: the exception raised (a ValueError; `arbjax.errors.UsageError` for a command
        line's config).
      flags: {field: flag} for a command line's fields whose flag is not the field's name
        ("rate_hz": "--rate").
      where: a file the values were read from: errors start with it and show values as JSON.
      placeholders: the config is a pytree re-created under tracing (`__post_init__` of a
        struct dataclass): leaves that are not numbers (tracers, None, the placeholders that
        JAX's tree utilities unflatten with) pass unchecked. Tracers pass in any case: the
        values they stand for were checked before tracing.
    """

    def __init__(self, config: Any, owner: str | None = None, *, error: type[ValueError] = ValueError,
                 flags: dict[str, str] | None = None, placeholders: bool = False, where: str | None = None):
        self.config = config
        self.where = where
        self.owner = type(config).__name__ if owner is None else owner
        self.error = error
        self.flags = flags or {}
        self.placeholders = placeholders

    def name(self, field: str) -> str:
        if field in self.flags:
            return self.flags[field]
        if self.owner == "--":
            return "--" + field.replace("_", "-")
        return f"{self.owner}.{field}" if self.owner else field

    def fail(self, field: str, why: str, shown: str | None = None) -> NoReturn:
        """Raises "<name>=<value>: <why>", the field's value as its repr (as JSON, with `where`
        before it), or `shown`. The error keeps `field` and `why` as attributes, for a reader
        that names the field its own way."""
        value = getattr(self.config, field, None)
        if shown is None:
            shown = json.dumps(value, default=repr)[:200] if self.where is not None else repr(value)
        err = self.error(f"{self.where + ': ' if self.where is not None else ''}{self.name(field)}={shown}: {why}")
        err.field, err.why = field, why
        raise err

    def types(self, hints: dict[str, Any]) -> None:
        """Each field of `hints` (`typing.get_type_hints` of a dataclass) that the config has is of
        its type: int, float (finite), str, bool, None, their unions and `tuple[X, ...]` (a list
        or tuple of X). Fields of other types are the config's own validation's to check."""
        for field, hint in hints.items():
            if hasattr(self.config, field) and not _of_type(getattr(self.config, field), hint):
                self.fail(field, f"must be {_type_words(hint)}")

    def number(self, *fields: str, low: float = -math.inf, high: float = math.inf,
               open_low: bool = False, open_high: bool = False, scalar: bool = False) -> None:
        """Each field a finite real number in the interval, or an array of them (every element
        checked) unless `scalar`; finite in float32 too (the programs' floats: 1e39 is inf there)."""
        why = "must be a finite number " + describe(low, high, open_low, open_high)
        for field in fields:
            value = getattr(self.config, field)
            if isinstance(value, jax.core.Tracer) or (self.placeholders and value is None):
                continue
            if isinstance(value, (bool, np.bool_, str)):
                self.fail(field, why.rstrip())
            try:
                x = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError, OverflowError):  # OverflowError: an int past float64
                if self.placeholders:
                    continue
                self.fail(field, why.rstrip())
            if (scalar and x.ndim) or not (np.all(np.abs(x) <= FLOAT32_MAX)
                                           and np.all(within(x, low, high, open_low, open_high))):
                self.fail(field, why.rstrip())

    def integer(self, *fields: str, low: int = 1, high: float = math.inf) -> None:
        """Each field an integer in [low, high]."""
        why = "must be an integer " + describe(low, high)
        for field in fields:
            value = getattr(self.config, field)
            if not is_int(value) or not low <= value <= high:
                self.fail(field, why)

    def seed(self, *fields: str) -> None:
        """Each field a PRNG seed: an integer a key takes, an int64."""
        for field in fields:
            value = getattr(self.config, field)
            if not is_int(value) or not -2**63 <= value < 2**63:
                self.fail(field, "must be an integer in [-2**63, 2**63) (a PRNG seed is an int64)")

    def integers(self, field: str, *, low: int = 1, high: float = math.inf, nonempty: bool = False) -> None:
        """The field a tuple of integers in [low, high] (layer widths)."""
        value = getattr(self.config, field)
        if not (isinstance(value, tuple) and (value or not nonempty)
                and all(is_int(v) and low <= v <= high for v in value)):
            self.fail(field, f"must be a {'non-empty ' if nonempty else ''}tuple of integers " + describe(low, high))

    def choice(self, field: str, choices: Iterable[Any]) -> None:
        choices = tuple(choices)
        value = getattr(self.config, field)
        if not isinstance(value, (str, bool, int, type(None))) or value not in choices:
            self.fail(field, f"choose from {choices}")

    def names(self, field: str, choices: Iterable[str], item: str) -> None:
        """The field a non-empty sequence of distinct names from `choices` (shown comma-joined)."""
        choices = tuple(choices)
        value = getattr(self.config, field)
        shown = ",".join(map(str, value)) if isinstance(value, tuple) else repr(value)
        if not isinstance(value, (tuple, list)) or not value or any(v not in choices for v in value):
            self.fail(field, f"choose from {choices}", shown=shown)
        if len(set(value)) != len(value):
            self.fail(field, f"names a {item} twice", shown=shown)

    def pair(self, *fields: str, optional: bool = False) -> None:
        """Each field a finite (low, high) pair with low <= high (or None, if `optional`)."""
        for field in fields:
            r = getattr(self.config, field)
            if optional and r is None:
                continue
            if not (isinstance(r, (tuple, list)) and len(r) == 2
                    and all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) for v in r)
                    and r[0] <= r[1]):
                self.fail(field, f"must be {'None or ' if optional else ''}a finite (low, high) pair")


def _of_type(value: Any, hint: Any) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is float:
        if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)):
            return False
        try:
            return math.isfinite(float(value))
        except OverflowError:
            return False
    if hint is int:
        return is_int(value)
    if hint in (str, bool):
        return isinstance(value, hint)
    if hint is type(None):
        return value is None
    if origin in (typing.Union, types.UnionType):
        return any(_of_type(value, a) for a in args)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return isinstance(value, (list, tuple)) and all(_of_type(v, args[0]) for v in value)
    return True


def _type_words(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    words = {float: "a finite number", int: "an integer", str: "a string", bool: "true or false",
             type(None): "null"}
    if hint in words:
        return words[hint]
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_words(a) for a in args)
    if origin is tuple:
        plural = {float: "finite numbers", int: "integers", str: "strings"}
        return f"a list of {plural.get(args[0], _type_words(args[0]))}"
    return str(hint)
