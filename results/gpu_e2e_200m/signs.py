"""The three early signs of a stalled end-to-end draw (docs/experiments.md, eighty-sixth and
eighty-seventh sessions), read from train logs: A, the air-time reward per second of episode at
iteration 400, at 0.40 or more; B, the policy std at iteration 600, below 0.67; C, the training
success at iteration 600, below 25 %. Each, when it holds, predicts that the draw's model_2039
succeeds on fewer than 20 % of the paper's hard trials.

    python results/gpu_e2e_200m/signs.py                    # every seed's train_s<seed>_its*.log.xz here
    python results/gpu_e2e_200m/signs.py LOG [LOG ...]      # one run's segments (plain or .xz logs)

The GPU script (results/gpu_e2e_kl/gpu_e2e_kl.sh) prints a run's row at the end of every call,
so that the readings reach the call's reply even when its files do not come back.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("curves_200m", HERE / "curves.py")
curves_200m = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(curves_200m)
kl_curves = curves_200m.kl_curves  # the log parser, which curves.py already loads

Row = dict[str, float]
# (name, iteration, reading, predicts a stall, how the reading is printed)
SIGNS: tuple[tuple[str, int, Callable[[Row], float], Callable[[float], bool], str], ...] = (
    ("A", 400, lambda r: r["air_time_reward"] / r["episode_s"], lambda v: v >= 0.40, "{:.3f}"),
    ("B", 600, lambda r: r["policy_std"], lambda v: v < 0.67, "{:.3f}"),
    ("C", 600, lambda r: r["train_success"], lambda v: v < 0.25, "{:.0%}"),
)


def readings(rows: list[Row]) -> list[str]:
    """One cell per sign: its reading and what it predicts, or 'not logged' where the logs do
    not reach (or end a segment at) that iteration."""
    cells = []
    for name, it, read, stalls, fmt in SIGNS:
        logged = kl_curves.logged_at(rows, (it,))
        if not logged:
            cells.append(f"{name}: not logged")
            continue
        value = read(logged[0])
        cells.append(f"{name}: {fmt.format(value)} ({'stall' if stalls(value) else 'no stall'})")
    return cells


def table(runs: dict[str, list[Row]]) -> str:
    lines = ["| run | last iteration logged | sign A at 400 | sign B at 600 | sign C at 600 |",
             "| --- | --- | --- | --- | --- |"]
    for label, rows in runs.items():
        last = max((r["iteration"] for r in rows), default=-1)
        lines.append(f"| {label} | {last} | " + " | ".join(readings(rows)) + " |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if argv:
        missing = [a for a in argv if not Path(a).is_file()]
        if missing:
            print(f"signs.py: no such log: {missing[0]}", file=sys.stderr)
            return 2
        rows = sorted((r for a in argv for r in kl_curves.parse(Path(a))), key=lambda r: r["iteration"])
        runs = {Path(argv[0]).name.split(".")[0]: rows}
    else:
        runs = {f"seed {seed}": curves_200m.load(seed) for seed in curves_200m.SEEDS}
    print(table(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
