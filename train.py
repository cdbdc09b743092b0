"""Train a dexloco task with rsl-rl's PPO.

    python train.py task=confined_hier [num_envs=4000] [max_iterations=1500] [max_minutes=M] [seed=0] [device=cuda]
                    [run_name=NAME] [resume=PATH|RUN_DIR] [init_at_random_ep_len=BOOL] [log_root=logs]
                    [print_config=true] [section.field=value ...] [train.section.field=value ...]

Writes logs/<task>/<timestamp>[_<run_name>]/: config.json (the resolved env and train configs),
tensorboard events, progress.csv (one row per iteration) and model_<it>.pt checkpoints, each
written atomically and carrying its run config. One progress line per iteration with an ETA.
``max_minutes`` ends the run cleanly (with a checkpoint) once that much time has passed, and so
does Ctrl-C, after the iteration under way (a second Ctrl-C quits at once); resume continues
it: the env-step count, the goal curriculum and the earlier progress rows carry over.
``resume=RUN_DIR`` takes that run's latest model_<it>.pt. ``init_at_random_ep_len`` (rsl-rl's
name; true by default on a resume, false on a fresh start) starts each env at a random point of its
first episode, so that time-outs do not come in step; those shortened episodes are not counted in
the episode statistics (envs.confined.ConfinedEnv.randomise_episode_ages). ``print_config=true`` prints the
resolved run config (what config.json would hold) as JSON and exits, building and writing nothing.
"""

from __future__ import annotations

import json
import shlex
import signal
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner

from dexloco import registry
from dexloco.cli import (RunConfig, UsageError, atomic_torch_save, atomic_write_json, check_writable, load_checkpoint,
                         load_weights, parse_bool, parse_int, parse_kv, pick_device, resolve_checkpoint, run_main,
                         saved_env_steps, split_overrides)
from dexloco.config import apply_overrides
from dexloco.distributed import (RankSyncCheck, any_rank, context_from_env, init_cpu_group, leave_group, rank_device,
                                 rank_seeds)
from dexloco.managers import GoalCurriculum, find_manager

OWNED = {"task", "num_envs", "max_iterations", "max_minutes", "seed", "device", "run_name", "resume", "log_root",
         "print_config", "init_at_random_ep_len"}


class StopEarly(Exception):
    """Raised between iterations to end a run before ``max_iterations``; the run then saves and ends."""


class StopOnCtrlC:
    """While in use, the first Ctrl-C asks the run to stop after the iteration under way (so that
    it is saved whole); a second quits at once, as Ctrl-C does elsewhere."""

    def __init__(self, say: Callable = print) -> None:
        self.requested = False
        self.say = say

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.say("[train] Ctrl-C: stopping after this iteration and saving it; Ctrl-C again quits at once",
                 flush=True)

    def __enter__(self) -> StopOnCtrlC:
        self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        signal.signal(signal.SIGINT, self._previous)


class CheckpointingRunner(OnPolicyRunner):
    """OnPolicyRunner whose checkpoints are written atomically and carry the run config.

    They also carry ``env_steps``, the env steps the policy has trained on over all its runs:
    iterations alone cannot give it once a run is resumed with another batch size.
    """

    env_steps = 0  # kept current by Progress

    def __init__(self, env, train_cfg: dict, log_dir: str | None, device: str, run: RunConfig) -> None:
        super().__init__(env, train_cfg, log_dir=log_dir, device=device)
        self.run_config = run

    def _configure_multi_gpu(self) -> None:
        ctx = context_from_env()
        if not (ctx.distributed and self.device == "cpu"):
            super()._configure_multi_gpu()
            return
        self.is_distributed = True
        self.gpu_world_size, self.gpu_global_rank, self.gpu_local_rank = ctx.world_size, ctx.rank, ctx.local_rank
        self.cfg["multi_gpu"] = init_cpu_group(ctx)

    def save(self, path: str, infos: dict | None = None) -> None:
        saved = self.alg.save()
        saved["iter"] = self.current_learning_iteration
        saved["infos"] = {"run_config": self.run_config.to_json(), "env_steps": int(self.env_steps), **(infos or {})}
        curriculum = find_manager(self.env, GoalCurriculum)
        if curriculum is not None:  # else a resumed run would restart every goal at the first distance
            saved["infos"]["curriculum"] = curriculum.state_dict()
        atomic_torch_save(saved, Path(path))


class Progress:
    """One line per iteration, and the same figures as a CSV row."""

    def __init__(self, env, steps_per_iteration: int, first_it: int, total_it: int, csv_path: Path | None,
                 max_seconds: float | None = None, first_env_steps: int = 0, say: Callable = print,
                 ctrl_c: StopOnCtrlC | None = None) -> None:
        self.max_seconds = max_seconds
        self.ctrl_c = ctrl_c
        self.say = say
        self.env = env.unwrapped
        self.steps_per_iteration = steps_per_iteration
        self.first_it, self.total_it = first_it, total_it
        self.start = time.perf_counter()
        self.csv_path = csv_path
        self.first_env_steps = self.env_steps = first_env_steps
        if csv_path is not None and not csv_path.exists():
            csv_path.write_text("iteration,env_steps,wall_s,steps_per_s,mean_return,success_rate,"
                                "success_easy,success_medium,success_hard\n")

    def __call__(self, runner, it: int, loss_dict: dict, stats_dict: dict) -> None:
        done_its = it - self.first_it + 1
        elapsed = time.perf_counter() - self.start
        self.env_steps = self.first_env_steps + done_its * self.steps_per_iteration
        runner.env_steps = self.env_steps
        rate = done_its * self.steps_per_iteration / max(elapsed, 1e-9)
        eta = elapsed / done_its * (self.total_it - it - 1)
        if self.max_seconds is not None:  # the run ends at max_minutes if that comes first
            eta = min(eta, max(self.max_seconds - elapsed, 0.0))
        stats = self.env.episode_stats.floats()
        ret, success = stats.get("Episode/return", 0.0), stats.get("Episode/success_rate", 0.0)
        levels = [stats.get(f"Episode/success_rate_{lv}", 0.0) for lv in ("easy", "medium", "hard")]
        self.say(f"[train] it {it + 1}/{self.total_it}  env_steps {self.env_steps:,}  {rate:,.0f} steps/s  "
                 f"return {ret:.3f}  success {100 * success:.1f}%  ETA {_hms(eta)}", flush=True)
        if runner.logger.writer is not None:
            runner.logger.writer.add_scalar("Perf/env_steps_per_s", rate, it)
        if self.csv_path is not None:
            with self.csv_path.open("a") as f:
                f.write(f"{it},{self.env_steps},{elapsed:.2f},{rate:.1f},{ret:.5f},{success:.5f},"
                        + ",".join(f"{v:.5f}" for v in levels) + "\n")
        if it + 1 < self.total_it:
            self._stop_if_asked(elapsed)

    def _stop_if_asked(self, elapsed: float) -> None:
        out_of_time = self.max_seconds is not None and elapsed >= self.max_seconds
        interrupted = self.ctrl_c is not None and self.ctrl_c.requested
        if any_rank(out_of_time or interrupted):  # all ranks stop at the same iteration, or they hang
            raise StopEarly("Ctrl-C" if interrupted else "max_minutes reached" if out_of_time
                            else "another rank stopped")


def trained_env_steps(checkpoint: dict, previous: RunConfig) -> int:
    """Env steps behind a checkpoint. One written before the count was saved is taken to have
    trained every iteration at its own run's batch size (true unless it was itself resumed
    with another one)."""
    saved = saved_env_steps(checkpoint)
    if saved is not None:
        return saved
    iterations = (checkpoint.get("iter") or 0) + 1
    return iterations * previous.train.num_steps_per_env * previous.env.num_envs * previous.world_size


def copy_history(checkpoint_path: Path, csv_path: Path, first_it: int) -> int:
    """Start ``csv_path`` with the resumed run's progress rows before ``first_it``, so that each
    run's progress.csv is the policy's whole curve (convergence is read from it). Returns the
    number of rows copied; none when the checkpoint has no progress.csv beside it."""
    earlier = checkpoint_path.parent / "progress.csv"
    if not earlier.is_file():
        return 0
    header, *rows = earlier.read_text().splitlines()
    kept = [r for r in rows if r and int(r.split(",", 1)[0]) < first_it]
    csv_path.write_text("\n".join([header, *kept]) + "\n")
    return len(kept)


def make_run_dir(log_root: Path, task: str, run_name: str) -> Path:
    """Make logs/<task>/<timestamp>[_<run_name>]; a suffix keeps an existing folder untouched,
    one that a run started in the same second made a moment ago included (a sweep's seeds)."""
    stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    name = stamp + (f"_{run_name}" if run_name else "")
    parent = log_root / task
    parent.mkdir(parents=True, exist_ok=True)
    run_dir, suffix = parent / name, 1
    while True:
        try:
            run_dir.mkdir()  # the check and the making in one step: no other run can come between
            return run_dir
        except FileExistsError:
            run_dir = parent / f"{name}-{suffix}"
            suffix += 1


def _hms(seconds: float) -> str:
    seconds = int(seconds)
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def main(argv: list[str]) -> int:
    args = parse_kv(argv)
    own, env_over, train_over = split_overrides(args, OWNED)
    if "task" not in own:
        raise UsageError(f"task=NAME is required; known tasks: {', '.join(registry.task_names())}")
    task = own["task"]
    spec = registry.get(task)
    try:
        ctx = context_from_env()
        device = rank_device(ctx, pick_device(own.get("device")))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    checkpoint, previous, resume = None, None, None
    if own.get("resume"):
        resume = resolve_checkpoint(own["resume"])
        checkpoint, previous = load_checkpoint(resume)
        if previous.task != task:
            raise UsageError(f"resume: {resume} was trained on {previous.task!r}, not {task!r}")
        env_cfg, train_cfg = previous.env, previous.train
    else:
        env_cfg, train_cfg = spec.env_cfg(), spec.train_cfg()
    if "num_envs" in own:
        env_over["num_envs"] = str(parse_int("num_envs", own["num_envs"], 1))
    if "seed" in own:
        seed = parse_int("seed", own["seed"])
        env_over["seed"] = train_over["seed"] = str(seed)
    if "max_iterations" in own:
        train_over["max_iterations"] = str(parse_int("max_iterations", own["max_iterations"], 1))
    max_seconds = None
    if "max_minutes" in own:
        try:
            max_seconds = 60.0 * float(own["max_minutes"])
        except ValueError:
            raise UsageError(f"max_minutes must be a number, got {own['max_minutes']!r}") from None
        if max_seconds <= 0:
            raise UsageError("max_minutes must be positive")
    if "run_name" in own:
        train_over["run_name"] = own["run_name"]
    # a resumed run starts every env at once with a policy that seldom falls, and stays in step
    random_ages = parse_bool("init_at_random_ep_len", own.get("init_at_random_ep_len", str(resume is not None)))
    env_cfg = apply_overrides(env_cfg, env_over)
    train_cfg = apply_overrides(train_cfg, {"experiment_name": task, **train_over}, prefix="train.")
    command = "python train.py " + " ".join(shlex.quote(a) for a in argv)
    run = RunConfig(task, env_cfg, train_cfg, world_size=ctx.world_size, command=command)
    if parse_bool("print_config", own.get("print_config", "false")):
        print(json.dumps(run.to_json(), indent=2))
        return 0
    if ctx.distributed:  # each rank its own terrains and noise; the saved config is rank 0's
        try:
            seed, terrain_seed = rank_seeds(env_cfg.seed, env_cfg.terrain.seed, ctx)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        env_cfg = apply_overrides(env_cfg, {"seed": seed, "terrain.seed": terrain_seed})
        print(f"[train] rank {ctx.rank}/{ctx.world_size} on {device}: num_envs={env_cfg.num_envs} per rank "
              f"({env_cfg.num_envs * ctx.world_size} in all), terrain seed {terrain_seed}", flush=True)

    log_root = Path(own.get("log_root", "logs"))
    if ctx.is_main:
        check_writable(log_root / task / "<time>", "log_root", folder=True)
    env = registry.make_env(task, cfg=env_cfg, device=device)  # fails before anything is written
    # rsl-rl draws the networks' initial weights, the action noise and the minibatch order from
    # torch's global generator, which torch 2.13 seeds afresh in every process: seeded here, one
    # command trains the same weights twice on CPU (each rank from its own sampling seed)
    torch.manual_seed(env_cfg.seed)
    runner = CheckpointingRunner(env, train_cfg.to_rsl_rl(), None, device, run)
    if checkpoint is not None:  # a checkpoint of other shapes fails here, before the run's folder is made
        load_weights(runner, checkpoint, resume)
    run_dir = make_run_dir(log_root, task, train_cfg.run_name) if ctx.is_main else None
    if run_dir is not None:
        runner.logger.log_dir = str(run_dir)  # rsl-rl's writer and checkpoints go there from learn() on
        atomic_write_json(run_dir / "config.json", run.to_json())
    start_it, start_steps = 0, 0
    csv_path = None if run_dir is None else run_dir / "progress.csv"
    if checkpoint is not None:
        runner.current_learning_iteration = checkpoint.get("iter") or 0
        start_it = runner.current_learning_iteration + 1
        start_steps = trained_env_steps(checkpoint, previous)
        curriculum = find_manager(env, GoalCurriculum)
        saved_curriculum = (checkpoint.get("infos") or {}).get("curriculum")
        if curriculum is not None and saved_curriculum is not None:
            curriculum.load_state_dict(saved_curriculum)
            print(f"[train] goal curriculum continued: mean distance {float(curriculum.distance.mean()):.2f} m")
        copied = copy_history(resume, csv_path, start_it) if csv_path is not None else 0
        print(f"[train] resumed from {resume} at iteration {start_it} after {start_steps:,} env steps"
              f" ({copied} earlier progress rows kept)")
    say = print if ctx.is_main else (lambda *a, **k: None)  # one voice: rank 0 speaks for all ranks
    steps_per_it = train_cfg.num_steps_per_env * env_cfg.num_envs
    ctrl_c = StopOnCtrlC(say)
    progress = Progress(env, steps_per_it * ctx.world_size, start_it, start_it + train_cfg.max_iterations,
                        csv_path, max_seconds, first_env_steps=start_steps, say=say, ctrl_c=ctrl_c)
    runner.iteration_callbacks.append(progress)
    if ctx.distributed:
        runner.iteration_callbacks.append(RankSyncCheck(train_cfg.save_interval, progress.total_it, say))
    say(f"[train] task {task}: {env_cfg.num_envs} envs on {device}, {train_cfg.max_iterations} iterations "
        f"of {steps_per_it:,} env steps; writing {run_dir}", flush=True)
    if device == "cpu" and checkpoint is None and "num_envs" not in own:
        say("[train] note: the defaults are sized for a GPU; on a few CPU cores the README's 'Learning on 2 cores "
            "in under an hour' settings reached 83-93 % success on easy terrain within the hour")
    if random_ages:
        env.unwrapped.randomise_episode_ages()
        say("[train] init_at_random_ep_len: every env starts at a random point of its first episode; "
            "those shortened episodes are not counted in the episode statistics")
    try:
        with ctrl_c:
            runner.learn(train_cfg.max_iterations)
    except StopEarly as stop:
        last = f"model_{runner.current_learning_iteration}.pt"  # rsl-rl numbers checkpoints from 0
        if run_dir is not None:
            runner.save(str(run_dir / last))
        say(f"[train] {stop} after iteration {runner.current_learning_iteration + 1}; saved {last}")
    finally:
        leave_group()
    env.unwrapped.sim.raise_on_overflow()
    say(f"[train] done: {progress.env_steps:,} env steps; checkpoints in {run_dir}")
    return 130 if ctrl_c.requested else 0  # a shell's `train && benchmark` stops where the user did


if __name__ == "__main__":
    run_main(main)
