"""Curves of the two gated-air-time runs (seeds 1 and 3, `min_speed_towards=0.1`) beside the
ungated 200 M-step runs of results/gpu_e2e_200m (every seed there): curves_s<seed>.csv for the
gated runs, a table of chosen iterations on stdout (the air-time reward per episode and per
second of episode among them), and curves.png. Parser, CSV and plot are results/gpu_e2e_kl/curves.py's.

    python results/gpu_e2e_gate/curves.py
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _module(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ungated = _module("ungated_curves", HERE.parent / "gpu_e2e_200m" / "curves.py")
GATED_SEEDS = ungated.seeds(HERE)


def main() -> None:
    runs = {f"seed {s}, gated": ungated.load(s, HERE) for s in GATED_SEEDS}
    for seed, rows in zip(GATED_SEEDS, runs.values()):
        ungated.kl_curves.write_curves(rows, HERE / f"curves_s{seed}.csv")
    runs.update({f"seed {s}": ungated.load(s) for s in ungated.SEEDS})
    print("| run | iteration (M steps) | air-time reward per episode | per second of episode | training success "
          "| episode (s) | goal distance (m) | policy std |\n| --- | --- | --- | --- | --- | --- | --- | --- |")
    for label, rows in runs.items():
        for r in ungated.kl_curves.logged_at(rows, (400, 600, 1000, 1600, 2000)):
            print(f"| {label} | {r['iteration']} ({r['env_steps'] / 1e6:.1f}) | {r['air_time_reward']:.2f} "
                  f"| {r['air_time_reward'] / r['episode_s']:.2f} | {100 * r['train_success']:.0f} % "
                  f"| {r['episode_s']:.1f} | {r['goal_distance_m']:.2f} | {r['policy_std']:.2f} |")
    ungated.kl_curves.plot_curves(runs, ("train_success", "air_time_reward", "goal_distance_m", "policy_std"),
                                  "confined_e2e to 200 M steps, 4096 envs: air time gated on speed towards the "
                                  "target (H200) and not (H100, seeds 4 and 5 H200)", HERE / "curves.png")


if __name__ == "__main__":
    main()
