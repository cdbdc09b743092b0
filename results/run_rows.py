"""The train.py runs under a log root as rows of a table: what the one-GPU harnesses
(results/nccl_one_gpu/run.sh, results/shared_gpu_ranks/run.sh) print and write at the end.

    python results/run_rows.py /tmp/runs OUT.json

One row per progress.csv under ROOT/<group>/<task>/<date>_<time>_<run_name>/: the run name,
world size and envs per rank (from config.json), iterations, env steps/s after the first 10
(warm-up) iterations over every rank's steps, and the last training success rate. Runs of one
iteration are left out. The JSON names the GPU and the versions.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from dexloco.provenance import device_name, versions  # noqa: E402
from dexloco.scaling import read_rows, steady_rate  # noqa: E402

WARMUP = 10


def run_rows(root: Path) -> list[dict]:
    rows = []
    for path in sorted(root.glob("*/*/*/progress.csv")):
        config = json.loads((path.parent / "config.json").read_text())
        data = read_rows(path)
        if len(data) < 2:
            continue
        rate, timed = steady_rate(data, min(WARMUP, len(data) - 1))
        rows.append({"run": path.parent.name.split("_", 2)[-1], "world_size": config["world_size"],
                     "envs_per_rank": config["env"]["num_envs"], "iterations": len(data),
                     "timed_iterations": timed, "env_steps_per_s": round(rate, 1),
                     "success_rate_last": data[-1]["success_rate"]})
    return rows


if __name__ == "__main__":
    root, out_path = Path(sys.argv[1]), Path(sys.argv[2])
    rows = run_rows(root)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    out_path.write_text(json.dumps({"device": device_name(device), "versions": versions(), "rows": rows}, indent=1))
    print(f"{'run':16} {'ranks':>5} {'envs/rank':>9} {'its':>4} {'env steps/s':>12}")
    for r in rows:
        print(f"{r['run']:16} {r['world_size']:5d} {r['envs_per_rank']:9d} {r['iterations']:4d} "
              f"{r['env_steps_per_s']:12.0f}")
