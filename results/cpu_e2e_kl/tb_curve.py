"""A run's progress.csv with the goal curriculum's distance, the learning rate, the episode length
and the policy's mean std per iteration added from its tensorboard events (eightieth session;
the goal distance only where the task has a curriculum).

    python results/cpu_e2e_kl/tb_curve.py RUN_DIR OUT.csv
"""
import csv, sys
from pathlib import Path
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

run, out = Path(sys.argv[1]), Path(sys.argv[2])
ea = EventAccumulator(str(run), size_guidance={"scalars": 0}); ea.Reload()
tags = {"goal_distance": "Curriculum/goal_distance", "learning_rate": "Optimizer/learning_rate",
        "episode_length_s": "Episode/length_s",
        "policy_std": "Model/mean_policy_std"}
cols = {k: {e.step: e.value for e in ea.Scalars(t)} for k, t in tags.items() if t in ea.Tags()["scalars"]}
progress = {int(r["iteration"]): r for r in csv.DictReader((run / "progress.csv").open())}
with out.open("w") as f:
    w = csv.writer(f); w.writerow(["iteration", "env_steps", "wall_s", "success_rate", *cols])
    for it, r in sorted(progress.items()):
        if it not in cols["policy_std"]:  # a run stopped by Ctrl-C: its last iteration's scalars unwritten
            continue
        w.writerow([it, r["env_steps"], r["wall_s"], r["success_rate"], *(f"{cols[k].get(it, float('nan')):.5g}" for k in cols)])
