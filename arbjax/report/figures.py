"""The evaluation's figures: Fig. 3's authority over the episode, and Fig. 2's paths with the
decision points and polar insets of the mixture."""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import vonmises
from arbjax.report.tables import USER_LABELS, Evaluation
from arbjax.task import intent as intent_lib
from arbjax.task.methods import METHOD_LABELS


def plot_authority(ev: Evaluation, path: pathlib.Path, bins: int = 20) -> None:
    """L2 distance of a^S to a^H and to the predicted sub-policy over normalised duration
    (Straight user), for each learned method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    learned = [m for m in ev.methods if m in ("combined", "env")]
    ui = ev.users.index("straight")
    fig, axes = plt.subplots(1, len(learned), figsize=(5 * len(learned), 3.6), squeeze=False)
    for ax, m in zip(axes[0], learned):
        mi = ev.methods.index(m)
        alive = ev.trace["alive"][ui, mi].reshape(-1, ev.trace["alive"].shape[-1])
        for key, label, colour in (("dist_human", "|a^S - a^H|", "tab:blue"),
                                   ("dist_predicted", "|a^S - a^R_pred|", "tab:orange")):
            d = ev.trace[key][ui, mi].reshape(alive.shape)
            sums, counts = np.zeros(bins), np.zeros(bins)
            for row_d, row_a in zip(d, alive):
                n = int(row_a.sum())
                if n == 0:
                    continue
                b = np.minimum((np.arange(n) / n * bins).astype(int), bins - 1)
                np.add.at(sums, b, row_d[:n])
                np.add.at(counts, b, 1)
            x = (np.arange(bins) + 0.5) / bins * 100
            ax.plot(x, sums / np.maximum(counts, 1), color=colour, label=label)
        ax.set_title(f"{METHOD_LABELS[m]}, Straight user")
        ax.set_xlabel("episode duration (%)")
        ax.set_ylabel("L2 distance (normalised actions)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_trajectories(arb_env, ev: Evaluation, path: pathlib.Path, key: jax.Array, user: str = "noisy_0.5") -> None:
    """One scene: Direct and Combined paths, decision points (multimodal FVMM), polar insets.

    `key` is the evaluation's key: the scene drawn is that of its first episode of seed 0.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from arbjax.report import plotting

    ui = ev.users.index(user)
    key = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, ui), 0), 0)
    state = arb_env.reset_with_user(key, arb_env.user_names.index(user))
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_axes([0.08, 0.08, 0.6, 0.85])
    scene = state.base.info["scene"]
    # The evaluation's first episode of seed 0 for this user is exactly this scene.
    plotting.draw_scene(ax, arb_env.env.config, scene, int(state.base.info["true_goal"]))
    styles = {"direct": ("0.3", "Direct control"), "combined": ("tab:blue", "Combined reward")}
    inset_points = []
    for m, (colour, label) in styles.items():
        if m not in ev.methods:
            continue
        mi = ev.methods.index(m)
        alive = ev.trace["alive"][ui, mi, 0, 0] > 0
        pos = ev.trace["pos"][ui, mi, 0, 0][alive]
        multi = ev.trace["multimodal"][ui, mi, 0, 0][alive]
        plotting.draw_path(ax, pos, colour, label)
        ax.plot(pos[multi, 1], pos[multi, 0], "o", mfc="none", mec="magenta", ms=6, zorder=7)
        if m == "combined":
            inset_points = [int(i) for i in np.linspace(0, len(pos) - 1, 3).round()]
    ax.plot([], [], "o", mfc="none", mec="magenta", label="decision point (FVMM multimodal)")
    ax.legend(loc="lower left", fontsize=8)
    # Polar insets: the mixture at a few points of the combined run (recomputed from the env).
    if inset_points:
        mi = ev.methods.index("combined")
        pos = ev.trace["pos"][ui, mi, 0, 0]
        angles = np.linspace(-np.pi, np.pi, 256)
        for j, t in enumerate(inset_points):
            s = arb_env.reset_with_user(key, arb_env.user_names.index(user))
            # Recompute sub-policies and scores at that point along the path.
            obs = s.base.obs.replace(gripper_pos=jnp.asarray(pos[t]))
            sub = arb_env.subpolicy.all_goals(obs) / arb_env.max_speed
            ist = intent_lib.init(obs.goal_pos, s.base.obs.gripper_pos, arb_env.intent_config)
            ist = intent_lib.update(ist, obs.gripper_pos, arb_env.intent_config)
            scores = intent_lib.scores(ist, arb_env.intent_config)
            mix = vonmises.from_subpolicies(sub, scores, arb_env.vonmises_config)
            dens = np.exp(np.asarray(jax.vmap(lambda a: vonmises.mixture_log_prob(a, *mix))(jnp.asarray(angles))))
            verdict = bool(vonmises.is_multimodal(mix, arb_env.vonmises_config))
            iax = fig.add_axes([0.72, 0.68 - 0.3 * j, 0.25, 0.25], projection="polar")
            iax.plot(angles, dens, "k--", lw=1)
            for gi in range(sub.shape[0]):
                comp = np.exp(np.asarray(vonmises.log_prob(jnp.asarray(angles), mix.locs[gi], mix.concentrations[gi])))
                iax.plot(angles, float(mix.weights[gi]) * comp, color=plotting.GOAL_COLOURS[gi], lw=1)
            iax.set_xticklabels([])
            iax.set_yticklabels([])
            iax.set_title(f"step {t}: {'multimodal' if verdict else 'unimodal'}\nscores "
                          + "/".join(f"{float(b):.2f}" for b in scores), fontsize=7)
            ax.annotate(str(j + 1), (pos[t, 1], pos[t, 0]), fontsize=9, color="tab:blue", zorder=8,
                        xytext=(4, 4), textcoords="offset points")
            iax.text(0.0, 1.05, str(j + 1), transform=iax.transAxes, fontsize=9, color="tab:blue")
    ax.set_title(f"{USER_LABELS[user]} user: Direct vs Combined; insets: mixture at points 1-3")
    fig.savefig(path, dpi=110)
    plt.close(fig)
