"""The settings of a teleoperation `Session` (`TeleopConfig`, the command line's options), checked
before anything starts."""

from __future__ import annotations

import dataclasses
import ipaddress
import re

from arbjax._validate import Fields, is_int
from arbjax.task.methods import METHODS


@dataclasses.dataclass(frozen=True)
class TeleopConfig:
    """Settings of a teleoperation session (the CLI's options)."""

    host: str = "127.0.0.1"
    port: int = 8765
    rate_hz: float = 20.0  # ticks per second; one environment step per tick
    method: str = "combined"  # assistance method at the start
    seed: int = 0  # scenes of episode e come from fold_in(PRNGKey(seed), e)
    assign_goals: bool = False  # the page assigns every goal (else the person picks one)
    record_dir: str | None = None  # default: <run>/teleop
    actor_seed: str = "best"  # trained seed whose actors assist: "best" or an index
    input_timeout_s: float = 0.5  # older input counts as no input (zero action)
    end_pause_s: float = 1.5  # the outcome stays on screen this long before the next scene
    allow_hosts: tuple[str, ...] = ()  # further names the server answers to (when not loopback)
    driver_idle_s: float = 5.0  # a driver silent this long can be replaced by another client
    access_token: str | None = None  # needed by every request; beyond loopback one is made if None

    def validate(self) -> TeleopConfig:
        # end_pause_s and driver_idle_s have no flag: they are named as fields.
        check = Fields(self, "--", flags={"rate_hz": "--rate", "input_timeout_s": "--input-timeout",
                                          "end_pause_s": "end_pause_s", "driver_idle_s": "driver_idle_s"})
        if not is_int(self.port) or not 0 <= self.port <= 65535:
            check.fail("port", "must be an integer in [0, 65535] (0: any free port)")
        check.seed("seed")
        check.number("rate_hz", low=20, high=120)  # ticks per second
        check.choice("method", METHODS)
        # The page sends input every 50 ms; a shorter timeout would drop a held key.
        check.number("input_timeout_s", low=0.1, high=10)  # seconds
        check.number("end_pause_s", low=0, high=60)
        check.number("driver_idle_s", low=1, high=600)
        if not isinstance(self.actor_seed, str) or (self.actor_seed != "best" and not self.actor_seed.isdigit()):
            check.fail("actor_seed", "'best' or a seed index >= 0")
        if not isinstance(self.host, str) or not self.host or any(c.isspace() for c in self.host):
            check.fail("host", "not a host name or address")
        for name in self.allow_hosts:  # a name the Host header may carry (IPv6 in brackets), never empty
            if not isinstance(name, str) or not _HOST_NAME.match(name):
                raise ValueError(f"--allow-host={name!r}: not a host name or address (without a port; an IPv6 one in [brackets])")
        if self.access_token is not None and (len(self.access_token) < 8 or not self.access_token.isascii()
                                              or not self.access_token.isprintable()):
            raise ValueError("--token: at least 8 printable ASCII characters")  # the token is not echoed
        return self


_HOST_NAME = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[^\s/:@\[\]]+)$")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False
