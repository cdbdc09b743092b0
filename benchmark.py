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
how far the timed-out ones had got. Success rate, collisions and contacts begun carry a
standard error from resampling whole terrains (the trials of one terrain share its pyramids, so
10 of them are not 10 independent draws). A trial's random draws come from the env's seeded
generator over the whole batch, so a terrain evaluated in another batch (``levels=hard`` alone,
another ``batch`` or ``envs_per_level``) gets other draws: compare runs made with the same
arguments (on hard, model_10150.pt's 97.6 % in the full batch is 97.3 % with ``levels=hard``;
results/paper_tables_reruns.md). Writes JSON and Markdown (``out``, default
logs/benchmark/<time>/benchmark.json) and a bar chart PNG beside them: the paper's three tables
(success, collisions, env steps), each of ours beside the paper's row. The env steps a run
needed to converge are read from the progress.csv beside each checkpoint. A run directory given
as checkpoint stands for its latest model_<it>.pt.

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

This script runs the trials; the per-level figures are dexloco.metrics.summarise's, the tables,
chart and comparison dexloco/report.py's.
"""

from __future__ import annotations

import gc
import math
import shlex
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import torch

from cfg.base import EVAL_SEED_OFFSET
from dexloco import registry
from dexloco.cli import (RunConfig, UsageError, atomic_write_bytes, check_task, check_writable, eval_env_cfg,
                         load_checkpoint, make_policy, parse_int, parse_kv, pick_device, resolve_checkpoint, run_main,
                         saved_env_steps, shipped_policy, split_overrides)
from dexloco.metrics import AUTHORS_COLUMNS, COLLISION_GROUPS, convergence_steps, read_progress, summarise
from dexloco.provenance import device_name, versions
from dexloco.report import comparison, load_results, write_outputs
from envs import terrain as T
from envs.confined import max_episode_length, resolve_backend
from rewards import terms

OWNED = {"checkpoint", "task", "envs_per_level", "levels", "trials", "seed", "terrain", "device", "batch", "actions",
         "out"}
ACTIONS = ("mean", "sample")
PROGRESS_EVERY_S = 15.0  # a CPU rollout of 3000 trials takes minutes; a GPU one seconds, and stays quiet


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
    authors = torch.as_tensor(AUTHORS_COLUMNS, device=dev)  # not contiguous: one index tensor, made once
    was_touching = torch.zeros(n, len(AUTHORS_COLUMNS), dtype=torch.bool, device=dev)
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

def output_path(value: str | None) -> Path:
    out = Path(value or Path("logs") / "benchmark" / datetime.now().strftime("%Y-%m-%d_%H-%M-%S") / "benchmark.json")
    if out.suffix != ".json":
        raise UsageError(f"out must name a .json file, got {out}")
    check_writable(out, "out")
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
        if out is not None:
            check_writable(out, "out")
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
            # the env's own back-references are weak (dexloco.weak_refs), but one cycle through it
            # (a policy's, a user's hook) would keep its memory until a rare full collection:
            # collect before the next env is built
            gc.collect()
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
