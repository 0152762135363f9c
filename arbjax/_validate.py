"""Config validation shared by the modules' frozen config dataclasses."""

from __future__ import annotations

import numpy as np


def check(name: str, value, ok, expected: str) -> None:
    """Raise ValueError naming `name` if `value` is concrete and not `ok`.

    Tracers (whose conversion to NumPy raises a TypeError), and the None and placeholder leaves
    that JAX unflattens pytrees with (vmap's in_axes, tree utilities), pass unchecked: the
    config is re-created under tracing.
    """
    if value is None:
        return
    try:
        concrete = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return
    if not np.all(ok(concrete)):
        raise ValueError(f"{name} must be {expected}, got {value!r}")
