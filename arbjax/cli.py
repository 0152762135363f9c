"""The argument parser every command line of arbjax builds.

`argparse` reads an argument that starts with "-" as a flag unless it looks like a negative
number, and its idea of one is a plain integer or decimal (`-10`, `-0.5`): `--collision-reward
-1e3` fails with "expected one argument", and `--collision-reward -inf` the same, where the
value should reach the config's own check ("must be a finite number"). `ArgumentParser` takes
every negative number Python's `float` reads, in any case: decimals, an exponent (`-1e3`,
`-2.5E-4`, `-.5e1`), digits grouped by underscores (`-1_000`), `-inf`, `-infinity`, `-nan`. An argument that is one of these never names
a flag (arbjax has no flag that looks like a number).
"""

from __future__ import annotations

import argparse
import re

_DIGITS = r"\d(?:_?\d)*"  # digits, with single underscores between them as Python writes them
NEGATIVE_NUMBER = re.compile(rf"^-(({_DIGITS}\.?(?:{_DIGITS})?|\.{_DIGITS})(e[-+]?{_DIGITS})?|inf|infinity|nan)$",
                             re.IGNORECASE)


class ArgumentParser(argparse.ArgumentParser):
    """`argparse.ArgumentParser` that reads a negative number in any of `float`'s forms as a value."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # argparse's own test for "looks like a negative number" (`_parse_optional`), an
        # attribute of the parser since Python 3.2; subparsers are built by the same class.
        self._negative_number_matcher = NEGATIVE_NUMBER
