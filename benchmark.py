"""The paper's evaluation: success rate, collisions and time to goal on unseen terrains.

    python benchmark.py [checkpoint=PATH ...] [task=A,B] [envs_per_level=100] [trials=10] [levels=easy,medium,hard]
                        [seed=0] [terrain=FILE.npz] [device=cuda] [batch=3000] [actions=mean] [out=PATH.json]

Without ``checkpoint=``, the policies shipped under pretrained/ (all three tasks, or those ``task``
names): ``python benchmark.py`` alone evaluates the README's results table.

Protocol (as the paper): 100 easy, 100 medium and 100 hard terrains drawn from evaluation seeds
(disjoint from every training seed), 10 trials each = 3000 trials, one episode per trial, no
observation noise, no domain randomisation, the final goal (no curriculum). ``terrain=FILE``
evaluates on your own terrains instead: a ``.npz`` with ``pyramids`` (E, 24, 6) float of
(x, y, z, l, w, h) per slot, ``mask`` (E, 24) bool and ``level`` (E,) names (see
``envs.terrain.Terrain.save``); every terrain runs ``trials`` times and results are grouped by
level name. Besides success, collisions and time to goal, each level reports the mean progress
(furthest trunk x beyond the start, capped at the goal's x, m) of all its trials, and the
collision count split by body group with the number of contacts that began, and how the failed
trials ended: a fall (trunk too low or tilted, or a diverged simulation) or the time limit, with
how far the timed-out ones had got. Success rate,
collisions and contacts begun carry a standard error from resampling whole terrains (the
trials of one terrain share its pyramids, so 10 of them are not 10 independent draws). Writes JSON and
Markdown (``out``, default logs/benchmark/<time>/benchmark.json) and a bar chart PNG beside
them: the paper's three tables (success, collisions, env steps), each of ours beside the
paper's row. The env steps a run needed to converge are read from the
progress.csv beside each checkpoint. A run directory given as checkpoint stands for its latest
model_<it>.pt.

    python benchmark.py tables=A.json,B.json,C.json out=PATH.json

merges earlier results (the same trials: same terrains, trials and seed) into one set of tables
without running anything.

    python benchmark.py compare=BASE.json,NEW.json[,...] [out=PATH.md]

prints, without running anything, each later result against the first (the first row of a
merged file is the base for the rest), level by level: success, collisions over successes and
contacts begun, each with its difference from the base and that difference's standard error,
resampling whole terrains paired across the two (dexloco.metrics.paired_difference) — the
figure to read before calling one checkpoint better than another. ``out`` also writes the table.

``actions=sample`` draws each action from the policy's Gaussian instead of taking its mean (the
protocol's ``mean``): a diagnostic for a policy that succeeds in training, where actions are
sampled, but not in evaluation.
"""

from __future__ import annotations

import json
import math
import shlex
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import torch

from cfg.base import EVAL_SEED_OFFSET
from dexloco import registry, robot
from dexloco.cli import (RunConfig, UsageError, atomic_write_bytes, atomic_write_json, check_task, eval_env_cfg,
                         load_checkpoint, make_policy, parse_int, parse_kv, pick_device, resolve_checkpoint, run_main,
                         saved_env_steps, shipped_policy, split_overrides)
from dexloco.metrics import APPROACHES, PAPER, convergence_steps, paired_difference, read_progress, terrain_se
from dexloco.provenance import device_name, versions
from envs import terrain as T
from envs.confined import max_episode_length, resolve_backend
from rewards import terms

OWNED = {"checkpoint", "task", "envs_per_level", "levels", "trials", "seed", "terrain", "device", "batch", "actions",
         "out"}
ACTIONS = ("mean", "sample")
PROGRESS_EVERY_S = 15.0  # a CPU rollout of 3000 trials takes minutes; a GPU one seconds, and stays quiet
# Our collision count split by body group (per policy step, summed over the trial), and the
# count nearest the authors' (trunk, thighs and calves, no hips): contacts that begin, so a calf
# resting on a pyramid for a second counts once rather than 50 times.
COLLISION_GROUPS = {"trunk": robot.part_columns((robot.TRUNK,)), "hips": robot.part_columns(robot.HIPS),
                    "thighs": robot.part_columns(robot.THIGHS), "calves": robot.part_columns(robot.CALVES)}
_AUTHORS_COLUMNS = robot.part_columns((robot.TRUNK, *robot.THIGHS, *robot.CALVES))


def evaluation_terrain(envs_per_level: int, seed: int, file: str | None, levels: list[str]) -> T.Terrain:
    if file:
        try:
            return T.Terrain.load(file)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    unknown = [lv for lv in levels if lv not in T.LEVELS]
    if unknown or not levels:
        raise UsageError(f"levels must be a comma-separated subset of {','.join(T.LEVELS)}, got {','.join(levels)!r}")
    # one generator per level: the easy set is the same whether or not medium and hard run too
    return T.Terrain.concat([T.generate({lv: envs_per_level}, seed=EVAL_SEED_OFFSET + seed + 7 * T.LEVELS.index(lv))
                             for lv in levels])


def run_trials(task: str, run, checkpoint: dict, terrain: T.Terrain, trials: int, device: str, seed: int,
               env_over: dict, sample: bool = False, label: str = "") -> dict[str, np.ndarray]:
    """One episode per (terrain, trial); returns per-trial arrays in terrain-major order. With a
    ``label``, a rollout that runs longer than PROGRESS_EVERY_S reports how far it has got."""
    ids = torch.arange(terrain.num_envs).repeat_interleave(trials)
    cases = terrain.subset(ids)
    cfg = eval_env_cfg(run.env, {"num_envs": cases.num_envs, "seed": seed, **env_over})
    env = registry.make_env(task, cfg=cfg, device=device, terrain=cases)
    policy, _ = make_policy(env, run, checkpoint, device, sample=sample)
    base = env.unwrapped
    n, dev = base.num_envs, base.device
    finished = torch.zeros(n, dtype=torch.bool, device=dev)
    success = torch.zeros(n, dtype=torch.bool, device=dev)
    fell = torch.zeros(n, dtype=torch.bool, device=dev)
    collisions = torch.zeros(n, device=dev)
    by_group = torch.zeros(n, len(COLLISION_GROUPS), device=dev)
    onsets = torch.zeros(n, device=dev)
    authors = torch.as_tensor(_AUTHORS_COLUMNS, device=dev)  # not contiguous: one index tensor, made once
    was_touching = torch.zeros(n, len(_AUTHORS_COLUMNS), dtype=torch.bool, device=dev)
    duration = torch.zeros(n, device=dev)
    start_x, goal_x = float(cases.start_xy[0]), float(cases.goal_xy[0])
    furthest = torch.full((n,), start_x, device=dev)
    obs = env.get_observations()
    steps = base.max_episode_length + 1
    started = reported = time.perf_counter()
    with torch.inference_mode():
        for t in range(steps):
            active = ~finished
            # capped: a robot that misses the goal circle and runs on out of the tunnel gets no more
            furthest = torch.where(active, torch.maximum(furthest, base.trunk_pos[:, 0].clamp(max=goal_x)), furthest)
            obs, _, dones, _ = env.step(policy(obs))
            collisions += active * terms.collision(base)  # the reward's own count
            by_group += active[:, None] * torch.stack(
                [base.contacts[:, cols].sum(1) for cols in COLLISION_GROUPS.values()], 1)
            touching = base.contacts[:, authors]
            onsets += active * (touching & ~was_touching).sum(1)
            was_touching = touching
            newly = dones & active
            success |= newly & base.success
            fell |= newly & base.fell  # a diverged world counts as a fall, as in training
            duration = torch.where(newly, torch.full_like(duration, (t + 1) * base.dt), duration)
            finished |= dones
            if t % 50 == 49:  # the loop's one host sync, every 50 steps
                if bool(finished.all()):
                    break
                now = time.perf_counter()
                if label and now - reported > PROGRESS_EVERY_S:
                    reported = now
                    print(f"[benchmark] {label}: policy step {t + 1}/{steps}, {float(finished.float().mean()):.0%} "
                          f"of {n} trials ended, at most {(now - started) / (t + 1) * (steps - t - 1):.0f} s more",
                          file=sys.stderr, flush=True)
    base.sim.raise_on_overflow()
    return {"success": success.cpu().numpy(), "fell": fell.cpu().numpy(), "collisions": collisions.cpu().numpy(),
            "collisions_by_group": by_group.cpu().numpy(), "collision_onsets": onsets.cpu().numpy(),
            "time_s": duration.cpu().numpy(), "progress_m": (furthest - start_x).cpu().numpy(),
            "level": np.array(cases.level)}


def summarise(trials: dict[str, np.ndarray], trials_per_terrain: int = 1) -> dict:
    """Per-level figures of terrain-major per-trial arrays, with standard errors (terrain_se)."""
    out = {}
    terrain_of = np.arange(len(trials["level"])) // trials_per_terrain
    for level in dict.fromkeys(trials["level"].tolist()):
        sel = trials["level"] == level
        ok = sel & trials["success"]
        # every episode ends on the goal, a fall or the time limit: what is neither timed out
        timed_out = sel & ~trials["success"] & ~trials["fell"]
        terrain = np.unique(terrain_of[sel], return_inverse=True)[1]

        def per_terrain(values: np.ndarray) -> np.ndarray:
            return np.bincount(terrain, weights=values[sel].astype(float))

        tried, won = per_terrain(np.ones(len(sel))), per_terrain(trials["success"])
        scraped = per_terrain(trials["collisions"] * trials["success"])
        begun = per_terrain(trials["collision_onsets"] * trials["success"])
        out[level] = {"success_rate": float(trials["success"][sel].mean()), "trials": int(sel.sum()),
                      "successes": int(ok.sum()),
                      "mean_collisions": float(trials["collisions"][ok].mean()) if ok.any() else None,
                      "mean_collisions_by_group": ({g: float(trials["collisions_by_group"][ok, k].mean())
                                                    for k, g in enumerate(COLLISION_GROUPS)} if ok.any() else None),
                      "mean_collision_onsets": float(trials["collision_onsets"][ok].mean()) if ok.any() else None,
                      "mean_time_s": float(trials["time_s"][ok].mean()) if ok.any() else None,
                      "mean_progress_m": float(trials["progress_m"][sel].mean()),
                      "fall_rate": float(trials["fell"][sel].mean()),
                      "timeout_rate": float(timed_out.sum() / sel.sum()),
                      # how far the robots that ran out of time got: stuck at the first pyramids, or nearly there
                      "mean_progress_timed_out_m": float(trials["progress_m"][timed_out].mean()) if timed_out.any() else None,
                      "terrains": len(tried),
                      # per-terrain sums, in terrain order: two checkpoints on the same trials can be
                      # compared terrain by terrain (terrain_se of the paired difference)
                      "per_terrain": {"trials": tried.astype(int).tolist(), "successes": won.astype(int).tolist(),
                                      "falls": per_terrain(trials["fell"]).astype(int).tolist(),
                                      "collisions": scraped.tolist(), "collision_onsets": begun.tolist()},
                      "success_rate_se": terrain_se(won, tried),
                      "mean_collisions_se": terrain_se(scraped, won),
                      "mean_collision_onsets_se": terrain_se(begun, won)}
    return out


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


def output_path(value: str | None) -> Path:
    out = Path(value or Path("logs") / "benchmark" / datetime.now().strftime("%Y-%m-%d_%H-%M-%S") / "benchmark.json")
    if out.suffix != ".json":
        raise UsageError(f"out must name a .json file, got {out}")
    return out


def episode_iterations(run: RunConfig) -> int:
    """Training iterations one full-length episode spans: a run's warm-up (read_progress)."""
    return math.ceil(max_episode_length(run.env) / run.train.num_steps_per_env)


def trained_steps(checkpoint: dict, progress: tuple[np.ndarray, np.ndarray] | None) -> float | None:
    """The checkpoint's own count (resumes included); else the last progress row's."""
    saved = saved_env_steps(checkpoint)
    if saved is not None:
        return float(saved)
    return float(progress[0][-1]) if progress else None


def _earlier_results_args(argv: list[str], mode: str, purpose: str) -> tuple[list[str], str | None]:
    """The JSON paths of ``mode=A.json,B.json`` and ``out``, the one other argument these modes take."""
    args = parse_kv(argv)
    extra = sorted(set(args) - {mode, "out"})
    if extra:
        raise UsageError(f"{mode}= {purpose} and takes only out=, not {', '.join(extra)}")
    return [p for p in args[mode].split(",") if p], args.get("out")


def main(argv: list[str]) -> int:
    command = "python benchmark.py " + " ".join(shlex.quote(a) for a in argv)
    if any(w.startswith("compare=") for w in argv):
        inputs, out_arg = _earlier_results_args(argv, "compare", "sets earlier results side by side")
        out = Path(out_arg) if out_arg is not None else None
        if out is not None and out.suffix != ".md":
            raise UsageError(f"compare writes Markdown: out must name a .md file, got {out}")
        table = comparison(load_results(inputs, mode="compare"))
        print(table, end="")
        if out is not None:
            atomic_write_bytes(out, table.encode())
            print(f"wrote {out}")
        return 0
    if any(w.startswith("tables=") for w in argv):
        inputs, out_arg = _earlier_results_args(argv, "tables", "merges earlier results")
        results = load_results(inputs)
        out = output_path(out_arg)
        if any(out.resolve() == Path(p).resolve() for p in inputs):
            raise UsageError(f"out={out} is one of the tables= inputs; name a new file")
        write_outputs(results, out, command)
        return 0
    checkpoints = [w.partition("=")[2] for w in argv if w.startswith("checkpoint=")]
    args = parse_kv([w for w in argv if not w.startswith("checkpoint=")])
    own, env_over, train_over = split_overrides(args, OWNED)
    if train_over:
        raise UsageError(f"benchmark.py evaluates and does not train: train.{next(iter(train_over))} has no effect here")
    envs_per_level = parse_int("envs_per_level", own.get("envs_per_level", "100"), 1)
    trials = parse_int("trials", own.get("trials", "10"), 1)
    seed = parse_int("seed", own.get("seed", "0"), 0)
    batch = parse_int("batch", own.get("batch", "3000"), 1)
    device = pick_device(own.get("device"))
    actions = own.get("actions", "mean")
    if actions not in ACTIONS:
        raise UsageError(f"actions must be one of {', '.join(ACTIONS)}, got {actions!r}")
    levels = [lv for lv in own.get("levels", ",".join(T.LEVELS)).split(",") if lv]
    terrain = evaluation_terrain(envs_per_level, seed, own.get("terrain"), levels)
    out = output_path(own.get("out"))
    tasks = [t for t in own.get("task", "").split(",") if t]
    paths = ([resolve_checkpoint(c) for c in checkpoints] if checkpoints
             else [shipped_policy(t) for t in tasks or registry.task_names()])
    loaded = [(path, *load_checkpoint(path)) for path in paths]  # every input checked before any rollout
    for path, _, run in loaded if checkpoints else ():  # a shipped policy is of its task by construction
        check_task(path, run, tasks)
    per_chunk = max(1, batch // trials)
    results = []
    for k, (path, checkpoint, run) in enumerate(loaded):
        start = time.perf_counter()
        parts = []
        for c0 in range(0, terrain.num_envs, per_chunk):
            chunk = terrain.subset(range(c0, min(terrain.num_envs, c0 + per_chunk)))
            parts.append(run_trials(run.task, run, checkpoint, chunk, trials, device, seed, env_over,
                                    sample=actions == "sample", label=Path(path).name))
            done = min(terrain.num_envs, c0 + per_chunk)
            elapsed = time.perf_counter() - start
            eta = elapsed / done * (terrain.num_envs - done) + elapsed * (len(loaded) - k - 1) * terrain.num_envs / done
            print(f"[benchmark] {Path(path).name}: {done}/{terrain.num_envs} terrains × {trials} trials, "
                  f"ETA {eta:.0f} s", file=sys.stderr, flush=True)
        merged = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
        progress = read_progress(Path(path).parent / "progress.csv", warmup=episode_iterations(run))
        results.append({
            "task": run.task, "checkpoint": str(path), "device": device_name(torch.device(device)),
            # MuJoCo C is deterministic only for one machine type and one release: name both
            "backend": resolve_backend(eval_env_cfg(run.env, env_over).sim.backend, torch.device(device)),
            "versions": versions(), "command": command, "env_overrides": env_over, "envs_per_level": envs_per_level if not own.get("terrain") else None,
            "trials_per_terrain": trials, "seed": seed, "actions": actions, "terrain": own.get("terrain") or f"eval seed {EVAL_SEED_OFFSET + seed}",
            "levels": summarise(merged, trials),
            "convergence_steps": convergence_steps(*progress) if progress else None,
            "trained_env_steps": trained_steps(checkpoint, progress),
            "wall_s": round(time.perf_counter() - start, 1),
        })
    write_outputs(results, out, command)
    return 0

if __name__ == "__main__":
    run_main(main)
