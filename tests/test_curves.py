"""python -m dexloco.curves: several runs' progress.csv in one figure."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from dexloco import curves

HEADER = ["iteration", "env_steps", "wall_s", "steps_per_s", "mean_return", "success_rate"]


def write_progress(path: Path, rows: list[tuple[float, float, float]]) -> Path:
    """A train.py-shaped progress.csv from (env_steps, wall_s, success_rate) rows."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for k, (steps, wall, success) in enumerate(rows):
            w.writerow([k, steps, wall, 1000.0, -1.0, success])
    return path


def test_figure_and_first_reaching(tmp_path, capsys):
    early = write_progress(tmp_path / "early" / "progress.csv", [(1e6, 60, 0.0), (2e6, 120, 0.6), (3e6, 180, 0.9)])
    late = write_progress(tmp_path / "late" / "progress.csv", [(1e6, 60, 0.0), (2e6, 120, 0.1), (3e6, 180, 0.4)])
    out = tmp_path / "fig" / "curves.png"
    assert curves.main([f"kl 0.02=run=a={early}", str(late), "--target", "0.5", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = capsys.readouterr().out
    assert "| kl 0.02=run=a | 3 | 3.0 M | 3.0 | 0.900 | 2.0 M, 2.0 |" in table  # the label keeps its own '='
    assert "| late | 3 | 3.0 M | 3.0 | 0.400 | never |" in table  # a bare path is named by its folder


def test_resumed_minutes_add_up(tmp_path):
    path = write_progress(tmp_path / "p.csv", [(1e6, 50, 0.0), (2e6, 100, 0.2), (3e6, 40, 0.4), (4e6, 90, 0.6)])
    curve = curves.read_curve("r", path, "success_rate")
    assert curve.wall_s == [50, 100, 140, 190]
    assert curves.first_reaching(curve, 0.5) == (4e6, 190)


def test_after_steps_keeps_a_resumed_segment(tmp_path, capsys):
    path = write_progress(tmp_path / "r" / "progress.csv",
                          [(1e6, 50, 0.0), (2e6, 100, 0.2), (3e6, 40, 0.9), (4e6, 90, 0.6)])
    out = tmp_path / "resumed.png"
    assert curves.main([str(path), "--after-steps", "2e6", "--target", "0.5", "--out", str(out)]) == 0
    assert "| r | 2 | 4.0 M | 3.2 | 0.600 | 3.0 M, 2.3 |" in capsys.readouterr().out  # minutes from the first segment
    with pytest.raises(SystemExit) as exc:
        curves.main([str(path), "--after-steps", "4e6", "--out", str(tmp_path / "none.png")])
    assert exc.value.code == 2
    assert "r: no row after 4,000,000 env steps (its last: 4,000,000)" in capsys.readouterr().err
    assert not (tmp_path / "none.png").exists()


def _empty(d: Path) -> Path:
    (d / "empty.csv").write_text(",".join(HEADER) + "\n")
    return d / "empty.csv"


def _not_csv(d: Path) -> Path:
    (d / "other.json").write_text("[\n  {\"a\": 1}\n]\n")
    return d / "other.json"


def _cut_short(d: Path) -> Path:
    path = write_progress(d / "p.csv", [(1e6, 60, 0.1)])
    path.write_text(path.read_text() + "1,2000000\n")  # a run killed mid-write
    return path


@pytest.mark.parametrize("make, extra, message", [
    (lambda d: d / "absent.csv", [], "no such file"),
    (_empty, [], "no rows"),
    (_not_csv, [], "no column 'env_steps'"),
    (_cut_short, [], "is not a number"),
    (lambda d: write_progress(d / "p.csv", [(1e6, 60, 0.1)]), ["--column", "goal_rate"], "no column 'goal_rate'"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, make, extra, message):
    out = tmp_path / "curves.png"
    with pytest.raises(SystemExit) as exc:
        curves.main([str(make(tmp_path)), "--out", str(out), *extra])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err.strip().splitlines()[-1]
    assert not out.exists()


def test_figure_format_is_checked(tmp_path, capsys):
    path = write_progress(tmp_path / "p.csv", [(1e6, 60, 0.1)])
    with pytest.raises(SystemExit) as exc:
        curves.main([str(path), "--out", str(tmp_path / "curves.jpg")])
    assert exc.value.code == 2
    assert "--out must end in .png, .pdf or .svg" in capsys.readouterr().err
