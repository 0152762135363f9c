"""The teleoperation protocol: the messages a page may send, and the frames it is sent. Pure.

A page posts JSON messages (`parse_message` validates them: 400 with the reason otherwise) and
reads frames, JSON objects of plain values (`finite` keeps them valid JSON). One client drives a
session at a time: it `claim`s the session and sends its token with every control message
(`NotDriving` otherwise); `client_id` is the short public name recordings and frames use.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any

import numpy as np

MAX_BODY_BYTES = 1024
MESSAGE_TYPES = ("claim", "input", "goal", "method", "abort")


class MessageError(ValueError):
    """A client message that breaks the protocol; the text is sent back as the reason."""


class NotDriving(Exception):
    """A control message from a client that does not hold the driver token of the session."""


def client_id(token: str) -> str:
    """A short public name for the client holding `token` (recordings, frames), not the token."""
    return hashlib.sha256(token.encode()).hexdigest()[:8]


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MessageError(f"{name}={value!r} is not a number")
    value = float(value)  # bounded by the parser: finite or infinite, never an overflow
    if not math.isfinite(value):
        raise MessageError(f"{name}={value!r} is not finite")
    return value


def _reject_constant(name: str):
    raise MessageError(f"{name} is not a number JSON allows")


def _bounded_int(text: str) -> int:
    """JSON integers, bounded before conversion: no message needs more than 15 digits, and a
    310-digit one would overflow float() and a 5,000-digit one int()."""
    if len(text.lstrip("-")) > 15:
        raise MessageError(f"integer {text[:20]}... has {len(text.lstrip('-'))} digits, more than 15")
    return int(text)


def _bounded_float(text: str) -> float:
    if len(text) > 40:
        raise MessageError(f"number {text[:20]}... is {len(text)} characters long, more than 40")
    return float(text)


def parse_message(body: bytes, num_goals: int, methods: tuple[str, ...]) -> dict[str, Any]:
    """Validates one client message (the JSON body of `POST /api`). Pure.

    Messages:
      `{"type": "input", "action": [x, y]}`: the person's action, normalised, robot frame (x
        away from the robot, y to its left); each component a finite number in [-1, 1] (the
        norm is clipped to 1 by the step).
      `{"type": "goal", "goal": k | null}`: the goal the person picked (0 <= k < G) for the
        coming episode, or null to have one assigned.
      `{"type": "method", "method": name}`: one of `methods`.
      `{"type": "abort"}`: end the episode now (recorded as "aborted") and draw a new scene.
      `{"type": "claim"}`: ask to drive (`Session.claim`); the reply carries the session token
        that the other messages then need (header `X-Arbjax-Session`).

    Returns:
      The message as a dict (`action` as a float list).

    Raises:
      MessageError: naming the bad field and value.
    """
    if len(body) > MAX_BODY_BYTES:
        raise MessageError(f"message of {len(body)} bytes, more than {MAX_BODY_BYTES}")
    try:
        msg = json.loads(body.decode("utf-8"), parse_constant=_reject_constant, parse_int=_bounded_int,
                         parse_float=_bounded_float)
    except UnicodeDecodeError as err:
        raise MessageError(f"message is not UTF-8 ({err})") from err
    except json.JSONDecodeError as err:
        raise MessageError(f"message is not JSON ({err})") from err
    if not isinstance(msg, dict):
        raise MessageError(f"message is a JSON {type(msg).__name__}, expected an object")
    kind = msg.get("type")
    if kind not in MESSAGE_TYPES:
        raise MessageError(f"type={kind!r}: expected one of {MESSAGE_TYPES}")
    allowed = {"input": {"type", "action"}, "goal": {"type", "goal"}, "method": {"type", "method"},
               "abort": {"type"}, "claim": {"type"}}[kind]
    unknown = sorted(set(msg) - allowed)
    if unknown:
        raise MessageError(f"{kind} message: unexpected fields {unknown}")
    missing = sorted(allowed - set(msg))
    if missing:
        raise MessageError(f"{kind} message: missing fields {missing}")
    if kind == "input":
        action = msg["action"]
        if not isinstance(action, list) or len(action) != 2:
            raise MessageError(f"action={action!r}: expected a list of 2 numbers")
        values = [_number(v, f"action[{i}]") for i, v in enumerate(action)]
        for i, v in enumerate(values):
            if not -1.0 <= v <= 1.0:
                raise MessageError(f"action[{i}]={v!r} outside [-1, 1]")
        return {"type": "input", "action": values}
    if kind == "goal":
        goal = msg["goal"]
        if goal is not None and (isinstance(goal, bool) or not isinstance(goal, int) or not 0 <= goal < num_goals):
            raise MessageError(f"goal={goal!r}: expected an integer in [0, {num_goals}) or null")
        return {"type": "goal", "goal": goal}
    if kind == "method":
        if msg["method"] not in methods:
            raise MessageError(f"method={msg['method']!r}: expected one of {methods}")
        return {"type": "method", "method": msg["method"]}
    return {"type": kind}


def rounded(x, digits=4):
    """Rounded plain-Python copy of an array for the JSON frames."""
    return np.round(np.asarray(x, np.float64), digits).tolist()


def finite(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (JSON null)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value


def task_frame(view: dict[str, Any], steps: list[dict[str, Any]], start_pos: Any, scene: dict[str, Any],
               env_config: Any, capsule_radius: float) -> dict[str, Any]:
    """The task's part of a frame (docs/teleop.md's schema): the scene, the arm, the path so far,
    the sub-policies, scores and mixture density at this state, and the last step's actions."""
    last = steps[-1] if steps else None
    (x0, y0), (x1, y1) = env_config.workspace_bounds()
    path = [start_pos] + [s["gripper_pos"] for s in steps]
    return {
        "step": len(steps), "episode_length": env_config.episode_length,
        "scene": {"goals": rounded(scene["goal_pos"]), "obstacle": rounded(scene["obstacle_pos"]),
                  "obstacle_radius": rounded(scene["obstacle_radius"]), "start": rounded(scene["start_pos"]),
                  "goal_radius": env_config.goal_radius, "goal_tolerance": env_config.goal_tolerance,
                  "workspace": [[x0, y0], [x1, y1]]},
        "arm": {"a": rounded(view["capsule_a"]), "b": rounded(view["capsule_b"]), "radius": capsule_radius},
        "gripper": rounded(view["gripper_pos"]),
        "path": rounded(np.stack(path)),
        "path_multimodal": [bool(s["multimodal"]) for s in steps],
        "sub_actions": rounded(view["sub_actions"]), "scores": rounded(view["scores"]),
        "predicted_goal": int(np.argmax(view["scores"])), "multimodal": bool(view["multimodal"]),
        "density": rounded(view["density"]),
        "human_action": rounded(last["user_action"]) if last else [0.0, 0.0],
        "executed_action": rounded(last["executed_action"]) if last else [0.0, 0.0],
        "dist_to_human": rounded(last["dist_to_human"]) if last else None,
        "dist_to_predicted": rounded(last["dist_to_predicted"]) if last else None,
        "history": {"dist_to_human": [rounded(s["dist_to_human"], 3) for s in steps],
                    "dist_to_predicted": [rounded(s["dist_to_predicted"], 3) for s in steps]},
        "collision": bool(last["collision"] > 0) if last else False,
        "boundary": bool(last["boundary"] > 0) if last else False,
        "collision_steps": int(sum(float(s["collision"]) for s in steps)),
    }
