"""Top-down pictures of the scene: table, workspace, goals, obstacle, arm links and paths.

Impure (draws with matplotlib); used by the CLI commands and the evaluation figures.
`python -m arbjax.report.plotting --out scene.png` writes a reset scene and a scripted straight-line
rollout toward the true goal.
"""

from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches  # noqa: E402

from arbjax import cli, compilation  # noqa: E402
from arbjax import env as env_lib  # noqa: E402
from arbjax.robot import kinematics  # noqa: E402

GOAL_COLOURS = ("tab:red", "tab:green", "tab:blue", "tab:orange", "tab:purple", "tab:brown")


def draw_scene(ax, config: env_lib.EnvConfig, scene: env_lib.Scene, true_goal: int | None = None) -> None:
    """Table workspace (boundary), goals (true goal ringed), obstacle, start point."""
    (x0, y0), (x1, y1) = config.workspace_bounds()
    ax.add_patch(patches.Rectangle((y0, x0), y1 - y0, x1 - x0, fill=True, fc="#f3ead9", ec="k", lw=1.5))
    o = np.asarray(scene.obstacle_pos)
    ax.add_patch(patches.Circle((o[1], o[0]), float(scene.obstacle_radius), fc="0.5", ec="k", zorder=3))
    for g, p in enumerate(np.asarray(scene.goal_pos)):
        ax.add_patch(patches.Circle((p[1], p[0]), config.goal_radius, fc=GOAL_COLOURS[g % 6], ec="k", zorder=3))
        ax.add_patch(patches.Circle((p[1], p[0]), config.goal_tolerance, fill=False, ls=":", ec=GOAL_COLOURS[g % 6]))
        if true_goal is not None and g == int(true_goal):
            ax.add_patch(patches.Circle((p[1], p[0]), config.goal_radius + 0.012, fill=False, ec="k", lw=2, zorder=4))
    s = np.asarray(scene.start_pos)
    ax.plot(s[1], s[0], "k^", ms=8, zorder=4)
    # Robot's view: x (forward) up the page, y (left) to the left.
    ax.set_xlim(y1 + 0.12, y0 - 0.2)
    ax.set_ylim(-0.05, x1 + 0.05)
    ax.set_aspect("equal")
    ax.set_xlabel("y (m)")
    ax.set_ylabel("x (m)")


def draw_arm(ax, kin: kinematics.Kinematics, params: kinematics.ArmParams, alpha: float = 1.0) -> None:
    """The arm's capsules projected on the table, as thick segments."""
    a, b = np.asarray(kin.capsule_a), np.asarray(kin.capsule_b)
    r = np.asarray(params.capsule_radius)
    for i in range(a.shape[0]):
        ax.plot([a[i, 1], b[i, 1]], [a[i, 0], b[i, 0]], "-", color="firebrick", alpha=0.35 * alpha,
                lw=2 * r[i] * 260, solid_capstyle="round", zorder=2)
        ax.plot([a[i, 1], b[i, 1]], [a[i, 0], b[i, 0]], "-", color="k", alpha=alpha, lw=0.8, zorder=2)


def draw_path(ax, path: np.ndarray, colour: str = "k", label: str | None = None, collisions=None) -> None:
    path = np.asarray(path)
    ax.plot(path[:, 1], path[:, 0], "-", color=colour, lw=2, label=label, zorder=5)
    if collisions is not None:
        hit = np.asarray(collisions) > 0
        ax.plot(path[hit, 1], path[hit, 0], "x", color="crimson", ms=6, zorder=6)


def straight_line_rollout(env: env_lib.BaxterReach, key: jax.Array):
    """Scripted user: straight at the true goal at top speed (ignores the obstacle)."""
    state = env.reset(key)

    def body(s, _):
        goal = s.info["scene"].goal_pos[s.info["true_goal"]]
        d = goal - s.obs.gripper_pos
        action = env.config.max_speed * d / jnp.sqrt(jnp.sum(d * d) + 1e-12)
        nxt = env.step(s, action)
        nxt = env_lib.hold_when_done(s, nxt)
        return nxt, (nxt.obs.gripper_pos, nxt.data.qpos, nxt.metrics["collision"], nxt.done)

    final, (path, qpos, collision, done) = jax.lax.scan(body, state, None, length=env.config.episode_length)
    return state, final, path, qpos, collision, done


def main(argv=None) -> None:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="scene.png", help="PNG file to write")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    env = env_lib.BaxterReach()
    start, final, path, qpos, collision, done = compilation.jit(straight_line_rollout, static_argnums=0)(
        env, jax.random.PRNGKey(args.seed))
    scene = start.info["scene"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
    draw_scene(axes[0], env.config, scene, int(start.info["true_goal"]))
    draw_arm(axes[0], kinematics.forward_kinematics(env.arm, start.data.qpos), env.arm)
    axes[0].set_title("reset scene (arm capsules projected)")
    draw_scene(axes[1], env.config, scene, int(start.info["true_goal"]))
    n = int(np.argmax(np.asarray(done))) + 1 if np.any(np.asarray(done)) else path.shape[0]
    for t in range(0, n, max(1, n // 5)):
        draw_arm(axes[1], kinematics.forward_kinematics(env.arm, qpos[t]), env.arm, alpha=0.3)
    full = np.concatenate([np.asarray(start.obs.gripper_pos)[None], np.asarray(path[:n])])
    draw_path(axes[1], full, "k", "straight-line user", np.concatenate([[0], np.asarray(collision[:n])]))
    axes[1].set_title(f"straight-line rollout: {int(np.sum(collision[:n]))} steps in collision (x)")
    axes[1].legend(loc="lower left")
    fig.tight_layout()
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
