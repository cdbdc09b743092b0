"""Per-iteration curves of the 200 M-step runs from their train logs (every seed with a
train_s<seed>_its*.log.xz here: seeds 0 to 10, seed 8 only to iteration 682), one to three
segments each, written as curves_s<seed>.csv, a table of chosen iterations on stdout, and
curves.png. The log parser, the CSV and the plot are the KL pair's (results/gpu_e2e_kl/curves.py).

    python results/gpu_e2e_200m/curves.py
"""

from __future__ import annotations

import importlib.util
import statistics
from pathlib import Path

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("kl_curves", HERE.parent / "gpu_e2e_kl" / "curves.py")
kl_curves = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(kl_curves)


def seeds(here: Path = HERE) -> list[int]:
    """The seeds with a train_s<seed>_its*.log.xz in ``here``."""
    return sorted({int(p.name.split("_")[1][1:]) for p in here.glob("train_s*_its*.log.xz")})


SEEDS = seeds()


def load(seed: int, here: Path = HERE) -> list[dict[str, float]]:
    """Every segment of one seed's run in ``here``, in iteration order (the segments' logs do not
    overlap)."""
    logs = sorted(here.glob(f"train_s{seed}_its*.log.xz"), key=lambda p: int(p.name.split("its")[1].split("-")[0]))
    return [row for log in logs for row in kl_curves.parse(log)]


def main() -> None:
    runs = {seed: load(seed) for seed in SEEDS}
    for seed, rows in runs.items():
        kl_curves.write_curves(rows, HERE / f"curves_s{seed}.csv")
    print("| seed | iteration (M steps) | goal distance (m) | at final goal | policy std "
          "| learning rate (median of the 100 iterations before) | training success | collision reward "
          "| episode (s) |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for seed, rows in runs.items():
        for r in kl_curves.logged_at(rows, (200, 400, 600, 800, 1000, 1200, 1400, 1600, 1800, 2000)):
            it = r["iteration"]
            lr = statistics.median(q["learning_rate"] for q in rows if it - 100 < q["iteration"] <= it)
            print(f"| {seed} | {it} ({r['env_steps'] / 1e6:.1f}) | {r['goal_distance_m']:.2f} | {r['at_final_goal']:.2f} "
                  f"| {r['policy_std']:.2f} | {lr:.1e} | {100 * r['train_success']:.0f} % "
                  f"| {r['collision_reward']:.1f} | {r['episode_s']:.1f} |")
    kl_curves.plot_curves({f"seed {seed}": rows for seed, rows in runs.items()},
                          ("goal_distance_m", "train_success", "collision_reward", "policy_std"),
                          "confined_e2e from scratch to 200 M steps, 4096 envs, desired_kl 0.01, "
                          "one H100 (seeds 0-3, 6-10) or H200 (4, 5)",
                          HERE / "curves.png")


if __name__ == "__main__":
    main()
