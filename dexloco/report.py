"""The benchmark's reports: the paper's tables beside ours in Markdown, the success bar chart,
the merge of earlier results and the paired comparison of checkpoints on the same trials.

benchmark.py runs the trials and calls these; they read only result dicts (as benchmark.py
writes them, one per checkpoint), so earlier JSON files are reported without running anything.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from dexloco.cli import UsageError, atomic_write_bytes, atomic_write_json
from dexloco.metrics import APPROACHES, COLLISION_GROUPS, PAPER, paired_difference
from envs import terrain as T


def _overrides(r: dict) -> str:
    """The env config overrides a result was evaluated with, as typed (empty for none)."""
    return " ".join(f"{k}={v}" for k, v in (r.get("env_overrides") or {}).items())


def checkpoint_names(results: list[dict]) -> list[str]:
    """Each result's checkpoint as the tables name it: the file name, with as many of its folders
    as tell it from another checkpoint of the same file name (``model_799.pt`` of two runs)."""
    paths = [Path(r["checkpoint"]).parts if r.get("checkpoint") else () for r in results]
    depth = [1] * len(paths)
    while True:
        names = ["/".join(p[-d:]) for p, d in zip(paths, depth)]
        clash = [k for k, n in enumerate(names)
                 if n and depth[k] < len(paths[k])
                 and any(m == n and paths[j] != paths[k] for j, m in enumerate(names) if j != k)]
        if not clash:
            return names
        for k in clash:
            depth[k] += 1


def _approach(r: dict, name: str, ours: bool = False) -> str:
    """The approach's name, with the checkpoint's name (checkpoint_names) and the overrides it was
    evaluated with, if any, so that the rows of several checkpoints of one approach stay apart;
    ``ours`` marks it as ours, for the rows beside the paper's."""
    notes = ", ".join(filter(None, ("ours" if ours else "", name, _overrides(r))))
    return APPROACHES.get(r["task"], r["task"]) + (f" ({notes})" if notes else "")


def _overrides_note(r: dict) -> str:
    over = _overrides(r)
    return f" ({over})" if over else ""


def _fmt(v: float | None, scale: float = 1.0, unit: str = "", se: float | None = None) -> str:
    if v is None:
        return "–"
    return f"{scale * v:.1f}" + ("" if se is None else f" ± {scale * se:.1f}") + unit


def markdown(results: list[dict]) -> str:
    """The paper's three tables (success, collisions, env steps), each of ours beside the paper's row."""
    levels = list(dict.fromkeys(k for r in results for k in r["levels"]))
    head = "| approach | " + " | ".join(levels) + " |\n| --- | " + " | ".join("---" for _ in levels) + " |"
    success, collisions = [head], [head]
    steps = ["| approach | env steps to convergence | env steps trained |", "| --- | --- | --- |"]

    def mega(v: float | None) -> str:
        return "–" if v is None else f"{v / 1e6:.1f} M"

    def row(label: str, cells) -> str:
        return f"| {label} | " + " | ".join(cells) + " |"

    def ours(by_level: dict, key: str, scale: float = 1.0, unit: str = ""):
        return (_fmt(by_level.get(k, {}).get(key), scale, unit, by_level.get(k, {}).get(f"{key}_se")) for k in levels)

    shown: set[str] = set()  # the paper's row once per task, before the first of ours
    for r, checkpoint in zip(results, checkpoint_names(results)):
        name = APPROACHES.get(r["task"], r["task"])
        paper = PAPER.get(r["task"]) if r["task"] not in shown else None
        shown.add(r["task"])
        if paper:
            coll = paper["collisions"] or {}
            label = f"{name} (paper)"
            success.append(row(label, (_fmt(paper["success"].get(k), unit=" %") for k in levels)))
            collisions.append(row(label, (_fmt(coll.get(k)) for k in levels)))
            steps.append(row(label, (mega(paper["convergence_steps"]), "–")))
        label = f"**{_approach(r, checkpoint, ours=True)}**"
        success.append(row(label, ours(r["levels"], "success_rate", 100, " %")))
        collisions.append(row(label, ours(r["levels"], "mean_collisions")))
        steps.append(row(label, (mega(r.get("convergence_steps")), mega(r.get("trained_env_steps")))))
    trials = "; ".join(f"{k}: {results[0]['levels'][k]['trials']} trials" for k in results[0]["levels"])
    spread = ("; ours ± one standard error, resampling whole terrains"
              if any("success_rate_se" in lv for r in results for lv in r["levels"].values()) else "")
    return (f"Success rate ({trials}{spread})\n\n" + "\n".join(success)
            + "\n\nMean collision count over successful trials\n\n" + "\n".join(collisions)
            + "\n\nTraining env steps (convergence: see dexloco.metrics.convergence_steps)\n\n" + "\n".join(steps) + "\n"
            + collision_breakdown(results) + failure_table(results) + evaluated_on(results))


def evaluated_on(results: list[dict]) -> str:
    """Where each result was evaluated: the machine, the physics backend and the package versions
    (results written before these were recorded show the machine only)."""
    lines = []
    for r, name in zip(results, checkpoint_names(results)):
        where = r.get("device", "?") + (f", {r['backend']} backend" if r.get("backend") else "")
        pkgs = ", ".join(f"{k} {v}" for k, v in r.get("versions", {}).items())
        lines.append(f"- {name}: {where}" + (f" ({pkgs})" if pkgs else ""))
    return "\nEvaluated on\n\n" + "\n".join(lines) + "\n"


def collision_breakdown(results: list[dict]) -> str:
    """Our collision count by body group, and the contacts begun; empty for results that predate them."""
    rows = []
    for r, checkpoint in zip(results, checkpoint_names(results)):
        name = _approach(r, checkpoint)
        for level, lv in r["levels"].items():
            groups, onsets = lv.get("mean_collisions_by_group"), lv.get("mean_collision_onsets")
            if groups is not None:
                rows.append(f"| {name} | {level} | " + " | ".join(_fmt(groups[g]) for g in COLLISION_GROUPS)
                            + f" | {_fmt(lv['mean_collisions'])} | {_fmt(onsets, se=lv.get('mean_collision_onsets_se'))} |")
    if not rows:
        return ""
    head = ("| approach | level | " + " | ".join(COLLISION_GROUPS) + " | all (the table above) "
            "| contacts begun (trunk, thighs, calves) |\n| --- | --- |" + " --- |" * (len(COLLISION_GROUPS) + 2))
    return ("\nOur collision count over successful trials by body group (body-steps in contact), and the number "
            "of contacts that began (the authors count trunk, thigh and calf contacts, no hips)\n\n"
            + head + "\n" + "\n".join(rows) + "\n")


def failure_table(results: list[dict]) -> str:
    """How the failed trials ended (fell or timed out) per level; empty for results that predate it."""
    rows = [f"| {_approach(r, name)} | {level} | {_fmt(1 - lv['success_rate'], 100, ' %')} "
            f"| {_fmt(lv['fall_rate'], 100, ' %')} | {_fmt(lv['timeout_rate'], 100, ' %')} "
            f"| {_fmt(lv['mean_progress_timed_out_m'])} |"
            for r, name in zip(results, checkpoint_names(results)) for level, lv in r["levels"].items()
            if "fall_rate" in lv]
    if not rows:
        return ""
    return ("\nHow the failed trials ended (share of all trials; a diverged simulation counts as a fall), and how far "
            "the trials that ran out of time had got (m beyond the start)\n\n"
            "| approach | level | failed | fell | timed out | progress when timed out (m) |\n"
            "| --- | --- | --- | --- | --- | --- |\n" + "\n".join(rows) + "\n")


def chart_series(results: list[dict]) -> tuple[list[str], list[tuple[str, list[float]]]]:
    """The bar chart's levels and its (label, success % per level) series, in the tables' order:
    the paper's bars once per task, before the first of ours."""
    levels = list(dict.fromkeys(k for r in results for k in r["levels"]))
    series, shown = [], set()
    for r, checkpoint in zip(results, checkpoint_names(results)):
        if r["task"] in PAPER and r["task"] not in shown:
            shown.add(r["task"])
            name = APPROACHES.get(r["task"], r["task"])
            series.append((f"{name} (paper)", [PAPER[r["task"]]["success"].get(k, 0) for k in levels]))
        ours = [100 * r["levels"].get(k, {}).get("success_rate", 0) for k in levels]
        series.append((_approach(r, checkpoint, ours=True), ours))
    return levels, series


def series_colors(n: int) -> list[tuple[float, float, float, float]]:
    """One colour per bar series, no two alike: matplotlib's default cycle repeats after 10, and a
    run's checkpoints side by side often number more."""
    from matplotlib import colormaps

    if n <= 10:
        return [colormaps["tab10"](k) for k in range(n)]
    if n <= 20:
        return [colormaps["tab20"](k) for k in range(n)]
    return [colormaps["turbo"](k / (n - 1)) for k in range(n)]


def bar_chart(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels, series = chart_series(results)
    columns = 2
    # the legend goes under the bars: inside, a long one hides the hard level's bars
    fig, ax = plt.subplots(figsize=(2 + 2 * len(levels), 3.2 + 0.2 * math.ceil(len(series) / columns)))
    width = 0.8 / len(series)
    for k, ((name, values), color) in enumerate(zip(series, series_colors(len(series)))):
        hatch = "//" if name.endswith("(paper)") else None
        ax.bar(np.arange(len(levels)) + k * width, values, width, label=name, hatch=hatch, color=color)
    ax.set_xticks(np.arange(len(levels)) + 0.4 - width / 2, levels)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=columns, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


PROTOCOL = ("envs_per_level", "trials_per_terrain", "seed", "terrain")


def load_results(paths: list[str], mode: str = "tables") -> list[dict]:
    """The per-checkpoint results of earlier benchmark JSONs; they must share one protocol."""
    if not paths:
        raise UsageError(f"{mode}= needs at least one benchmark JSON ({mode}=A.json,B.json,...)")
    results = []
    for path in paths:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise UsageError(f"{mode}: cannot read {path}: {exc}") from None
        rows = data.get("results", [data]) if isinstance(data, dict) else []
        if not rows or not all(isinstance(r, dict) and {"task", "checkpoint", "levels", *PROTOCOL} <= set(r) for r in rows):
            raise UsageError(f"{mode}: {path} is not a benchmark.py result")
        results += rows
    for r in results[1:]:
        differs = [k for k in PROTOCOL if r[k] != results[0][k]]
        if differs:
            raise UsageError(f"{mode}: {r['checkpoint']} was evaluated with other {', '.join(differs)} than "
                             f"{results[0]['checkpoint']}; the tables compare only the same trials")
    return results


# (label, per-terrain totals, per-terrain counts, scale, unit) of each compared figure
COMPARED = (("success", "successes", "trials", 100.0, " %"),
            ("collisions over successes", "collisions", "successes", 1.0, ""),
            ("contacts begun", "collision_onsets", "successes", 1.0, ""))


def comparison(results: list[dict]) -> str:
    """Markdown: every result after the first against the first, per level, paired terrain by terrain."""
    if len(results) < 2:
        raise UsageError("compare= needs a base and at least one result to set against it (compare=BASE.json,NEW.json)")
    for r in results:
        for level, by in r["levels"].items():
            if "per_terrain" not in by:
                raise UsageError(f"compare: {r['checkpoint']} holds no per-terrain sums for {level}; "
                                 "benchmark it again with this benchmark.py")
    base, names = results[0], checkpoint_names(results)
    lines = [f"Against {names[0]}{_overrides_note(base)}, on the same trials ({base['terrain']}, "
             f"{base['trials_per_terrain']} trials per terrain); ± one standard error of the difference, resampling "
             "whole terrains paired across the two", "",
             "| checkpoint | level | " + " | ".join(label for label, *_ in COMPARED) + " |",
             "| --- | --- |" + " --- |" * len(COMPARED)]
    for r, checkpoint in zip(results, names):
        for level in (lv for lv in T.LEVELS if lv in base["levels"] and lv in r["levels"]):
            b, n = base["levels"][level]["per_terrain"], r["levels"][level]["per_terrain"]
            if b["trials"] != n["trials"]:
                raise UsageError(f"compare: {r['checkpoint']} ran other trials than {base['checkpoint']} on {level}")
            cells = []
            for _, totals, counts, scale, unit in COMPARED:
                if totals not in n or totals not in b:
                    cells.append("–")
                    continue
                pair = [(np.asarray(x[totals], float), np.asarray(x[counts], float)) for x in (b, n)]
                value = pair[1][0].sum() / pair[1][1].sum() if pair[1][1].sum() else None
                cell = _fmt(value, scale, unit)
                if r is not base:
                    diff, se = paired_difference(*pair)
                    shift = "–" if diff is None else f"{scale * diff:+.1f}"
                    cell += f" ({shift}" + ("" if se is None else f" ± {scale * se:.1f}") + ")"
                cells.append(cell)
            lines.append(f"| {checkpoint}{_overrides_note(r)} | {level} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_outputs(results: list[dict], out: Path, command: str) -> None:
    table = markdown(results)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, results[0] if len(results) == 1 else {"command": command, "results": results})
    atomic_write_bytes(out.with_suffix(".md"), table.encode())
    bar_chart(results, out.with_suffix(".png"))
    print(table)
    print(f"wrote {out}, {out.with_suffix('.md')} and {out.with_suffix('.png')}")
