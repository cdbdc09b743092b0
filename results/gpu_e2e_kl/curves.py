"""Per-iteration curves of the two runs from their train logs (rsl-rl's block per iteration),
written as curves_kl0X_s0.csv, a table of chosen iterations on stdout, and curves.png.

    python results/gpu_e2e_kl/curves.py
"""

from __future__ import annotations

import csv
import lzma
import re
import statistics
from pathlib import Path

HERE = Path(__file__).resolve().parent
FIELDS = {  # the rsl-rl block's label -> our column
    "Learning rate": "learning_rate",
    "Mean policy std": "policy_std",
    "Episode/success_rate": "train_success",
    "Episode_Reward/collision": "collision_reward",
    "Episode_Reward/air_time": "air_time_reward",
    "Episode/length_s": "episode_s",
    "Curriculum/goal_distance": "goal_distance_m",
    "Curriculum/at_final_goal": "at_final_goal",
}
ROW = re.compile(r"^\s*(.+?):\s+(-?[\d.]+(?:e-?\d+)?)\s*$")
HEADER = re.compile(r"Learning iteration (\d+)/\d+")
ITERATION = re.compile(r"^\[train\] it (\d+)/\d+\s+env_steps ([\d,]+)")


def parse(log: Path) -> list[dict[str, float]]:
    """One row per iteration: the block under rsl-rl's `Learning iteration N` header, and the
    env steps of our `[train] it N+1` line. The log is read as xz if its name ends in .xz, else
    as plain text (a GPU host's log before it is packed)."""
    blocks: dict[int, dict[str, float]] = {}
    steps: dict[int, int] = {}
    it = None
    opener = lzma.open if log.suffix == ".xz" else open
    for line in opener(log, "rt"):
        if (m := HEADER.search(line)):
            it = int(m[1])
            blocks[it] = {}
        elif (m := ITERATION.match(line)):
            steps[int(m[1]) - 1] = int(m[2].replace(",", ""))
        elif it is not None and (m := ROW.match(line)) and m[1] in FIELDS:
            blocks[it][FIELDS[m[1]]] = float(m[2])
    return [{"iteration": i, "env_steps": steps[i], **blocks[i]} for i in sorted(blocks) if i in steps]


def write_curves(rows: list[dict[str, float]], path: Path) -> None:
    """``parse``'s rows as CSV, one column per field (blank where an iteration logged none)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, ["iteration", "env_steps", *FIELDS.values()])
        w.writeheader()
        w.writerows(rows)


def logged_at(rows: list[dict[str, float]], iterations: tuple[int, ...]) -> list[dict[str, float]]:
    """The rows of those iterations that logged rsl-rl's block (the last of a segment logs none)."""
    by_iteration = {r["iteration"]: r for r in rows}
    return [by_iteration[it] for it in iterations if it in by_iteration and "policy_std" in by_iteration[it]]


def main() -> None:
    runs = {kl: parse(HERE / f"train_e2e_kl{kl[2:]}_s0.log.xz") for kl in ("0.01", "0.02")}
    for kl, rows in runs.items():
        write_curves(rows, HERE / f"curves_kl{kl[2:]}_s0.csv")
    print("| KL target | iteration (M steps) | goal distance (m) | policy std "
          "| learning rate (median of the 100 iterations before) | training success | collision reward |\n"
          "| --- | --- | --- | --- | --- | --- | --- |")
    for kl, rows in runs.items():
        for r in logged_at(rows, (100, 200, 300, 400, 500, 658, 800, 1023)):
            it = r["iteration"]
            lr = statistics.median(q["learning_rate"] for q in rows if it - 100 < q["iteration"] <= it)
            print(f"| {kl} | {it} ({r['env_steps'] / 1e6:.1f}) | {r['goal_distance_m']:.2f} | {r['policy_std']:.2f} "
                  f"| {lr:.1e} | {100 * r['train_success']:.0f} % | {r['collision_reward']:.1f} |")
    plot_curves({f"desired_kl {kl}": rows for kl, rows in runs.items()},
                ("goal_distance_m", "policy_std", "learning_rate"),
                "confined_e2e from scratch, 4096 envs, seed 0, one H200", HERE / "curves.png", log_keys=("learning_rate",))


def plot_curves(runs: dict[str, list[dict[str, float]]], keys: tuple[str, ...], title: str, path: Path,
                log_keys: tuple[str, ...] = ()) -> None:
    """One panel per key, one line per run, against env steps; nothing without matplotlib."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    from dexloco.report import series_colors  # no two runs alike past the default cycle's ten colours

    fig, axes = plt.subplots(1, len(keys), figsize=(4.3 * len(keys), 3.6))
    for (label, rows), color in zip(runs.items(), series_colors(len(runs))):
        rows = [r for r in rows if "policy_std" in r]  # the last iteration of a segment logs no block
        x = [r["env_steps"] / 1e6 for r in rows]
        for ax, key in zip(axes, keys):
            ax.plot(x, [r[key] for r in rows], color=color, label=label, lw=0.8)
            ax.set_title(key.replace("_", " "))
            ax.set_xlabel("env steps (M)")
            if key in log_keys:
                ax.set_yscale("log")
    axes[0].legend(fontsize="x-small" if len(runs) > 10 else None)  # a dozen labels overflow the panel
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
