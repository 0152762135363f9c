"""Table 1 from an evaluation's results: the sound protocol's rows (every seed, means with 95%
t-intervals over the per-seed means) and the paper's (the best model, 15 episodes), as CSV and
Markdown, beside the paper's own numbers (`PAPER_TABLE1`)."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import pathlib
from typing import Any

import numpy as np

from arbjax.task.methods import METHOD_LABELS

USER_LABELS = {"noisy_0.5": "Noisy 0.5", "noisy_1.0": "Noisy 1.0", "straight": "Straight", "biased": "Biased",
               "laggy": "Laggy", "noop": "Noop-switching", "recorded": "Recorded human"}
# Table 1 of the paper: success (of 15), travel distance (cm, mean +- std), collisions (of 15).
PAPER_TABLE1 = {
    ("noisy_0.5", "combined"): (14, 53.68, 3.17, 0), ("noisy_0.5", "env"): (12, 53.06, 2.64, 2),
    ("noisy_0.5", "direct"): (14, 59.12, 16.09, 1),
    ("noisy_1.0", "combined"): (14, 59.41, 18.70, 0), ("noisy_1.0", "env"): (12, 53.99, 4.06, 2),
    ("noisy_1.0", "direct"): (14, 71.16, 13.23, 0),
    ("straight", "combined"): (13, 51.63, 1.65, 2), ("straight", "env"): (10, 54.02, 2.38, 9),
    ("straight", "direct"): (11, 49.19, 2.17, 7),
    ("biased", "combined"): (8, 54.60, 11.81, 0), ("biased", "env"): (6, 62.54, 21.46, 1),
    ("biased", "direct"): (3, 65.27, 22.21, 0),
}


@dataclasses.dataclass
class Evaluation:
    users: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: int
    episodes: int
    stats: dict[str, np.ndarray]  # each (U, M, S, E)
    trace: dict[str, np.ndarray] | None  # each (U, M, S, E, T, ...) or None
    figure: dict[str, Any] | None = None  # the trajectory figure's episode (report.figure_data) or None


def t_interval(values: np.ndarray) -> tuple[float, float]:
    """Mean and 95% half-width (Student's t over the given independent values)."""
    # Student's t quantile as scipy.stats.t.ppf computes it (scipy.special.stdtrit), without
    # importing scipy.stats (0.6 s).
    from scipy.special import stdtrit

    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return float("nan"), float("nan")
    if values.size == 1:
        return float(values[0]), float("nan")
    half = stdtrit(values.size - 1, 0.975) * values.std(ddof=1) / math.sqrt(values.size)
    return float(values.mean()), float(half)


def sound_rows(ev: Evaluation) -> list[dict[str, Any]]:
    rows = []
    for ui, u in enumerate(ev.users):
        for mi, m in enumerate(ev.methods):
            s = {k: v[ui, mi] for k, v in ev.stats.items()}  # (S, E)
            row = {"user": u, "method": m, "seeds": ev.seeds, "episodes_per_seed": ev.episodes}
            for name, key in (("success", "success"), ("travel_cm", "travel_cm"), ("collision", "collision"),
                              ("boundary", "boundary"), ("time_to_goal_s", "time_to_goal_s"),
                              ("decision_fraction", "decision_fraction")):
                if key == "time_to_goal_s":  # over the successful episodes of each seed
                    per_seed = np.array([np.nanmean(r) if np.any(np.isfinite(r)) else np.nan for r in s[key]])
                else:
                    per_seed = s[key].mean(axis=1)
                mean, half = t_interval(per_seed)
                row[name] = mean
                row[name + "_ci95"] = half
                finite = per_seed[np.isfinite(per_seed)]
                row[name + "_sd"] = float(finite.std(ddof=1)) if finite.size > 1 else float("nan")
            rows.append(row)
    return rows


def paper_rows(ev: Evaluation) -> list[dict[str, Any]]:
    """Table 1 layout: counts of `episodes` and travel mean +- std, one model per method."""
    rows = []
    for ui, u in enumerate(ev.users):
        for mi, m in enumerate(ev.methods):
            s = {k: v[ui, mi, 0] for k, v in ev.stats.items()}  # (E,)
            row = {"user": u, "method": m, "episodes": ev.episodes, "success": int(s["success"].sum()),
                   "travel_cm": float(s["travel_cm"].mean()), "travel_cm_std": float(s["travel_cm"].std(ddof=1)),
                   "collision": int(s["collision"].sum()), "boundary": int(s["boundary"].sum())}
            paper = PAPER_TABLE1.get((u, m))
            row["paper_success"], row["paper_travel_cm"], row["paper_travel_cm_std"], row["paper_collision"] = (
                paper if paper else (None, None, None, None))
            rows.append(row)
    return rows


def write_csv(rows: list[dict[str, Any]], path: pathlib.Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if v is None else (f"{v:.6g}" if isinstance(v, float) else v))
                             for k, v in r.items()})


def read_csv(path: pathlib.Path) -> list[dict[str, Any]]:
    """Reads a table back: numbers as float/int, empty cells as None."""
    def parse(v):
        if v == "":
            return None
        for cast in (int, float):
            try:
                return cast(v)
            except ValueError:
                pass
        return v

    with open(path, encoding="utf-8") as f:
        return [{k: parse(v) for k, v in r.items()} for r in csv.DictReader(f)]


def _fmt(mean, half, digits=2, pct=False):
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "-"
    scale = 100.0 if pct else 1.0
    text = f"{scale * mean:.{digits}f}"
    if half is not None and not (isinstance(half, float) and math.isnan(half)):
        text += f" ± {scale * half:.{digits}f}"
    return text + ("%" if pct else "")


MIN_SEEDS_FOR_INTERVAL = 5  # fewer seeds: mean +- sd over seeds, not a t-interval


def sound_markdown(rows) -> str:
    """The sound protocol's table: mean over seeds +- the 95% t-interval's half-width, or with
    fewer than `MIN_SEEDS_FOR_INTERVAL` seeds (the cpu preset's 2) +- the sd over seeds, said
    in a line above the table."""
    out = io.StringIO()
    seeds = int(rows[0]["seeds"]) if rows else 0
    spread = "_ci95" if seeds >= MIN_SEEDS_FOR_INTERVAL else "_sd"
    if spread == "_sd":
        out.write(f"Mean ± sd over {seeds} seeds ({int(rows[0]['episodes_per_seed'])} episodes each): too few "
                  f"seeds for an interval (from {MIN_SEEDS_FOR_INTERVAL} up).\n\n")
    out.write("| User | Assistance | Success | Travel (cm) | Collisions | Out of bounds | Time to goal (s) |\n")
    out.write("|---|---|---|---|---|---|---|\n")
    for r in rows:
        def cell(name, digits, pct=False):
            return _fmt(r[name], r.get(name + spread), digits, pct)

        out.write(f"| {USER_LABELS[r['user']]} | {METHOD_LABELS[r['method']]} | {cell('success', 1, True)} | "
                  f"{cell('travel_cm', 1)} | {cell('collision', 1, True)} | {cell('boundary', 1, True)} | "
                  f"{cell('time_to_goal_s', 2)} |\n")
    return out.getvalue()


def paper_markdown(rows) -> str:
    out = io.StringIO()
    out.write("| User | Assistance | Success | Travel (cm) | Collisions | paper: Success | paper: Travel (cm) | paper: Collisions |\n")
    out.write("|---|---|---|---|---|---|---|---|\n")
    for r in rows:
        n = r["episodes"]
        paper = (f"{r['paper_success']}/15 | {r['paper_travel_cm']:.2f} ± {r['paper_travel_cm_std']:.2f} | "
                 f"{r['paper_collision']}/15") if r["paper_success"] is not None else "- | - | -"
        out.write(f"| {USER_LABELS[r['user']]} | {METHOD_LABELS[r['method']]} | {r['success']}/{n} | "
                  f"{r['travel_cm']:.2f} ± {r['travel_cm_std']:.2f} | {r['collision']}/{n} | {paper} |\n")
    return out.getvalue()


# ------------------------------------------------------------------ figures
