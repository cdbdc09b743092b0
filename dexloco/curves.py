"""Training curves of several runs side by side, from their progress.csv files.

    python -m dexloco.curves "seed 0=logs/confined_hier/<run>/progress.csv" other/progress.csv \
        --out curves.png [--target 0.5] [--column success_rate] [--after-steps 67.2e6]

Each curve is ``LABEL=PATH`` or a bare ``PATH`` (labelled by its run folder). The figure has two
panels, the column against env steps and against wall-clock minutes: the first compares how
much a run learns per sample, the second what a machine gets done in an hour. A resumed run's
progress.csv carries its earlier segments, so its curve starts at the run's first iteration and
its minutes add up over the segments (start-up and the gaps between them left out).
``--after-steps N`` keeps only the rows after N env steps: a resumed segment seen close up.
"""

from __future__ import annotations

import argparse
import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dexloco.metrics import segment_starts

X_COLUMNS = ("env_steps", "wall_s")


@dataclass
class Curve:
    label: str
    env_steps: list[float]
    wall_s: list[float]  # since the first segment began (running_wall)
    values: list[float]


def parse_spec(spec: str) -> tuple[str, Path]:
    """``LABEL=PATH`` or ``PATH``; a bare path is labelled by the folder it is in."""
    label, sep, path = spec.rpartition("=")
    if not sep:
        path = spec
        label = Path(spec).parent.name or spec
    if not label or not path:
        raise ValueError(f"a curve is LABEL=PATH or PATH, got {spec!r}")
    return label, Path(path)


def read_curve(label: str, path: Path, column: str) -> Curve:
    """One run's column over its iterations; a clear error for a missing file, column or value."""
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no rows")
    for name in (*X_COLUMNS, column):
        if name not in rows[0]:
            raise ValueError(f"{path}: no column {name!r}; is it a progress.csv from train.py?")
    try:
        env_steps, wall_s, values = ([float(r[name]) for r in rows] for name in (*X_COLUMNS, column))
    except (TypeError, ValueError):  # TypeError: a row cut short, its missing cells read None
        raise ValueError(f"{path}: a row of {', '.join((*X_COLUMNS, column))} is not a number") from None
    return Curve(label, env_steps, running_wall(wall_s), values)


def after_steps(curve: Curve, env_steps: float) -> Curve:
    """The rows trained past ``env_steps``; minutes still count from the run's first segment."""
    keep = [k for k, steps in enumerate(curve.env_steps) if steps > env_steps]
    if not keep:
        raise ValueError(f"{curve.label}: no row after {env_steps:,.0f} env steps (its last: "
                         f"{curve.env_steps[-1]:,.0f})")
    return Curve(curve.label, *([column[k] for k in keep] for column in (curve.env_steps, curve.wall_s, curve.values)))


def running_wall(wall_s: list[float]) -> list[float]:
    """Seconds since the first segment began: each resume's wall_s starts again from zero."""
    wall = np.asarray(wall_s, dtype=float)
    out = wall.copy()
    for start in segment_starts(wall)[1:]:
        out[start:] += wall[start - 1]  # the segment before it ended at its own wall_s
    return out.tolist()


def first_reaching(curve: Curve, target: float) -> tuple[float, float] | None:
    """(env steps, wall seconds) of the first iteration at or above ``target``; None if never."""
    for steps, wall, value in zip(curve.env_steps, curve.wall_s, curve.values):
        if value >= target:
            return steps, wall
    return None


def plot(curves: list[Curve], out: Path, column: str, target: float | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dexloco.report import series_colors

    fig, (by_steps, by_minutes) = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for curve, color in zip(curves, series_colors(len(curves))):
        by_steps.plot([s / 1e6 for s in curve.env_steps], curve.values, color=color, label=curve.label, lw=1.2)
        by_minutes.plot([w / 60 for w in curve.wall_s], curve.values, color=color, lw=1.2)
    for ax, xlabel in ((by_steps, "env steps (M)"), (by_minutes, "wall clock (minutes)")):
        if target is not None:
            ax.axhline(target, color="0.5", ls="--", lw=0.8)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    by_steps.set_ylabel(column.replace("_", " "))
    fig.legend(loc="lower center", ncol=min(len(curves), 4), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06 + 0.05 * ((len(curves) - 1) // 4), 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def summary(curves: list[Curve], target: float | None) -> str:
    from dexloco.cli import markdown_table

    header = ["run", "iterations", "env steps", "minutes", "last value"]
    if target is not None:
        header.append(f"first at >= {target:g} (steps, minutes)")
    rows = []
    for c in curves:
        row: list[object] = [c.label, len(c.values), f"{c.env_steps[-1] / 1e6:.1f} M", f"{c.wall_s[-1] / 60:.1f}",
                             f"{c.values[-1]:.3f}"]
        if target is not None:
            hit = first_reaching(c, target)
            row.append("never" if hit is None else f"{hit[0] / 1e6:.1f} M, {hit[1] / 60:.1f}")
        rows.append(row)
    return markdown_table(header, rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dexloco.curves", description=__doc__.split("\n")[0])
    parser.add_argument("curves", nargs="+", metavar="LABEL=PATH", help="a run's progress.csv, optionally labelled")
    parser.add_argument("--out", required=True, help="the figure to write (.png, .pdf or .svg)")
    parser.add_argument("--column", default="success_rate", help="the progress.csv column to plot")
    parser.add_argument("--target", type=float, help="draw this level and report when each run first reaches it")
    parser.add_argument("--after-steps", type=float, metavar="N", help="plot only the rows after N env steps")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if out.suffix.lower() not in (".png", ".pdf", ".svg"):
        parser.error(f"--out must end in .png, .pdf or .svg, got {args.out!r}")
    from dexloco.cli import UsageError, check_writable

    try:
        check_writable(out, "--out")
        curves = [read_curve(*parse_spec(spec), args.column) for spec in args.curves]
        if args.after_steps is not None:
            curves = [after_steps(c, args.after_steps) for c in curves]
    except (UsageError, ValueError) as exc:
        parser.error(str(exc))
    plot(curves, out, args.column, args.target)
    print(summary(curves, args.target))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
