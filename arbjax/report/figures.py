"""The evaluation's figures: Fig. 3's authority over the episode, and Fig. 2's paths with the
decision points and polar insets of the mixture. Numpy and matplotlib only: what they draw is
the evaluation program's output (`Evaluation.trace`, `Evaluation.figure`)."""

from __future__ import annotations

import pathlib

import numpy as np

from arbjax.report import figure_data
from arbjax.report.tables import USER_LABELS, Evaluation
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


def plot_trajectories(env_config, ev: Evaluation, path: pathlib.Path) -> None:
    """One scene: Direct and Combined paths, decision points (multimodal FVMM), polar insets.

    The scene and the insets' mixtures are `ev.figure` (`report.figure_data`, computed by the
    evaluation program): the figure user's first episode of the first seed, whose paths are
    that episode's in `ev.trace`; the insets are drawn when the figure's method is Combined.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from arbjax.report import plotting

    data = ev.figure
    user = data["user"]
    ui = ev.users.index(user)
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_axes([0.08, 0.08, 0.6, 0.85])
    plotting.draw_scene(ax, env_config, data["scene"], int(data["true_goal"]))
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
        if m == "combined" and data["method"] == "combined":
            inset_points = [int(i) for i in np.linspace(0, len(pos) - 1, 3).round()]
    ax.plot([], [], "o", mfc="none", mec="magenta", label="decision point (FVMM multimodal)")
    ax.legend(loc="lower left", fontsize=8)
    # Polar insets: the mixture the arbitration saw at a few points of the combined run.
    if inset_points:
        pos = ev.trace["pos"][ui, ev.methods.index("combined"), 0, 0]
        verdicts = ev.trace["multimodal"][ui, ev.methods.index("combined"), 0, 0]
        angles = figure_data.ANGLES
        for j, t in enumerate(inset_points):
            iax = fig.add_axes([0.72, 0.68 - 0.3 * j, 0.25, 0.25], projection="polar")
            iax.plot(angles, data["density"][t], "k--", lw=1)
            for gi, comp in enumerate(data["components"][t]):
                iax.plot(angles, comp, color=plotting.GOAL_COLOURS[gi], lw=1)
            iax.set_xticklabels([])
            iax.set_yticklabels([])
            iax.set_title(f"step {t}: {'multimodal' if verdicts[t] else 'unimodal'}\nscores "
                          + "/".join(f"{float(b):.2f}" for b in data["scores"][t]), fontsize=7)
            ax.annotate(str(j + 1), (pos[t, 1], pos[t, 0]), fontsize=9, color="tab:blue", zorder=8,
                        xytext=(4, 4), textcoords="offset points")
            iax.text(0.0, 1.05, str(j + 1), transform=iax.transAxes, fontsize=9, color="tab:blue")
    ax.set_title(f"{USER_LABELS[user]} user: Direct vs Combined; insets: mixture at points 1-3")
    fig.savefig(path, dpi=110)
    plt.close(fig)
