"""Where the two seeds' last checkpoints go on easy terrains: per-trial heading and side of the
tunnel, from play.py's trajectory.npz files, written as heading.csv and heading.png (or, with
out=NAME, NAME.csv and NAME.png here).

    python play.py checkpoint=<seed run>/model_2039.pt level=easy seed=<k> video=false   # k = 0..5
    python results/gpu_e2e_200m/heading.py "seed 0=<seed 0 checkpoint dir>/play" "seed 1=<...>/play" [out=NAME]
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def yaw_deg(quat: np.ndarray) -> np.ndarray:
    w, x, y, z = quat.T
    return np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def trial_row(label: str, path: Path, d: np.lib.npyio.NpzFile) -> dict:
    yaw, pos, dt = yaw_deg(d["trunk_quat"]), d["trunk_pos"], float(d["dt"])
    turned = np.abs(yaw) > 45
    return {"run": label, "trial": path.parent.name, "success": bool(d["success"]),
            "time_s": round(len(pos) * dt, 2), "first_turn_past_45_deg_s": round(float(np.argmax(turned)) * dt, 2)
            if turned.any() else "", "min_y_m": round(float(pos[:, 1].min()), 2),
            "max_y_m": round(float(pos[:, 1].max()), 2), "final_x_m": round(float(pos[-1, 0]), 2),
            "final_yaw_deg": round(float(yaw[-1])), "collision_steps": int(d["collisions"].sum())}


def main(argv: list[str]) -> None:
    runs = dict(a.split("=", 1) for a in argv)
    name = runs.pop("out", "heading")
    rows, paths, trials = [], {}, []
    for label, folder in runs.items():
        for f in sorted(Path(folder).glob("*/trajectory.npz")):
            d = np.load(f)
            rows.append(trial_row(label, f, d))
            paths.setdefault(label, []).append(d["trunk_pos"])
            trials.append(f)
    wall_y = json.loads((trials[0].parent / "play.json").read_text())["env"]["terrain"]["wall_y"]
    with open(HERE / f"{name}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    for r in rows:
        print(r)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(paths), figsize=(6 * len(paths), 3.2), sharey=True)
    for ax, (label, trunks) in zip(np.atleast_1d(axes), paths.items()):
        for k, p in enumerate(trunks):
            ax.plot(p[:, 0], p[:, 1], lw=1, label=f"terrain {k}")
        ax.axhline(wall_y, color="k")
        ax.axhline(-wall_y, color="k")
        ax.set_title(f"{label}: trunk paths, {len(trunks)} unseen terrains")
        ax.set_xlabel("x (m)")
    np.atleast_1d(axes)[0].set_ylabel(f"y (m); walls at ±{wall_y:g} m")
    fig.tight_layout()
    fig.savefig(HERE / f"{name}.png", dpi=90)


if __name__ == "__main__":
    main(sys.argv[1:])
