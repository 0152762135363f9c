"""Teleoperation: a person drives the Baxter gripper from a web page while a trained arbitration
policy blends in live; every episode is recorded (`docs/teleop.md`).

`python -m arbjax.teleop --run DIR` serves the page. The pieces: `core` (the pure
human-in-the-loop step), `protocol` (messages and frames), `actors` (a run's actors and the
compiled step), `session` (the fixed-rate tick thread, impure), `server` (the HTTP front, impure) and `recording` (the episode
file format).
"""

from arbjax.teleop import actors, core, protocol, recording, server, session
from arbjax.teleop.core import HumanInTheLoop, TeleopState, make
from arbjax.teleop.recording import Episode, EvaluationSet, load_episode, load_evaluation_set, save_episode
from arbjax.teleop.server import MessageError, Session, TeleopConfig, load_run, make_server, parse_message

__all__ = [
    "Episode",
    "EvaluationSet",
    "HumanInTheLoop",
    "MessageError",
    "Session",
    "TeleopConfig",
    "TeleopState",
    "actors",
    "core",
    "load_episode",
    "load_evaluation_set",
    "load_run",
    "make",
    "make_server",
    "parse_message",
    "protocol",
    "recording",
    "save_episode",
    "server",
    "session",
]
