"""Scaling benchmark: training throughput of ``torchrun train.py`` at 1, 2, ... ranks.

    python -m dexloco.scaling --nproc 1 2 4 8 --num-envs 4096 --iterations 30 --out results/scaling.json

For each rank count N it launches ``torchrun --standalone --nproc_per_node=N train.py`` (rsl-rl's
distributed PPO; NCCL on ``cuda:<LOCAL_RANK>``, gloo with ``--device cpu``) for a short run of
``num_envs`` envs **per rank**, in a scratch log directory, and reads rank 0's progress.csv. The
rate is taken over the iterations after ``--warmup`` (Warp's kernel compilation, graph capture
and the first allocations are not throughput), counting every rank's env steps. Rows carry the
device, backend, world size, envs per rank and in all, env steps/s, the rate per rank and the
efficiency against one rank measured in the same call. ``--target-success F`` adds the wall time
and env steps (warm-up included) until the training success rate first reaches F: run that from
scratch with enough iterations, or ``max_minutes=M`` to cap each run. Prints a table, writes JSON
(+ Markdown) after every rank count so that a call cut short keeps what it measured. The runs'
directories (config, progress.csv, checkpoints) are scratch unless ``--keep DIR`` names a new
or empty directory for them.

On CPU the ranks share the machine's cores: each gets ``cores // N`` physics threads and as many
torch threads, so the table says what splitting one machine into processes costs, not what more
machines would give.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dexloco.metrics import trailing_mean
from dexloco.provenance import device_name, versions

ROOT = Path(__file__).resolve().parent.parent
SUCCESS_WINDOW = 20  # iterations the training success rate is averaged over for --target-success
SET_HERE = {"task": "use --task", "num_envs": "use --num-envs", "max_iterations": "use --iterations",
            "device": "use --device", "sim.threads": "use --threads-per-rank",
            "log_root": "each run writes to a scratch directory", "run_name": "runs are named by rank count"}


def read_rows(progress_csv: Path) -> list[dict[str, float]]:
    """The rows of a train.py progress.csv, as numbers."""
    header, *lines = progress_csv.read_text().strip().splitlines()
    cols = header.split(",")
    return [dict(zip(cols, map(float, line.split(",")))) for line in lines]


def steady_rate(rows: list[dict[str, float]], warmup: int) -> tuple[float, int]:
    """(env steps/s over the rows after the first ``warmup``, rows timed).

    Each row holds the run's cumulative env steps and wall time, so the rate is the difference
    between the last row and the last warm-up row."""
    if len(rows) <= warmup:
        raise ValueError(f"progress.csv has {len(rows)} iterations, need more than --warmup={warmup}")
    first = rows[warmup - 1] if warmup > 0 else {"env_steps": 0.0, "wall_s": 0.0}
    seconds = rows[-1]["wall_s"] - first["wall_s"]
    return (rows[-1]["env_steps"] - first["env_steps"]) / max(seconds, 1e-9), len(rows) - warmup


def time_to_success(rows: list[dict[str, float]], target: float, window: int = SUCCESS_WINDOW
                    ) -> tuple[float | None, float | None]:
    """(env steps, wall seconds) when the training success rate, a trailing mean over ``window``
    iterations, first reaches ``target``; (None, None) if it never does."""
    smooth = trailing_mean(np.array([r["success_rate"] for r in rows]), window)
    reached = np.flatnonzero(smooth >= target)
    if len(reached) == 0:
        return None, None
    row = rows[reached[0]]
    return row["env_steps"], row["wall_s"]


def launch(nproc: int, task: str, num_envs: int, iterations: int, device: str, log_root: Path,
           overrides: list[str], threads: int | None) -> Path:
    """One ``torchrun train.py`` run; returns its run directory. Rank 0's progress lines pass through."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
           str(ROOT / "train.py"), f"task={task}", f"num_envs={num_envs}", f"max_iterations={iterations}",
           f"device={device}", f"log_root={log_root}", f"run_name=scaling_{nproc}", *overrides]
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
        cmd.append(f"sim.threads={threads}")
    tail: list[str] = []
    with subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) as proc:
        for line in proc.stdout:
            tail = (tail + [line])[-30:]
            if line.startswith("[train] it "):
                print(f"  [{nproc} rank{'s' if nproc > 1 else ''}] {line.strip()}", file=sys.stderr, flush=True)
    if proc.returncode != 0:
        raise RuntimeError(f"torchrun with {nproc} ranks failed (exit {proc.returncode}):\n" + "".join(tail))
    runs = sorted((log_root / task).glob(f"*_scaling_{nproc}"))
    if len(runs) != 1:
        raise RuntimeError(f"torchrun with {nproc} ranks left {len(runs)} run directories in {log_root / task}")
    return runs[0]


def measure(nproc: int, task: str, num_envs: int, iterations: int, warmup: int, device: str,
            overrides: list[str], scratch: Path, target: float | None = None, command: str = "",
            threads_per_rank: int | None = None) -> dict:
    threads = None
    if device == "cpu":
        threads = threads_per_rank or max(1, (os.cpu_count() or 1) // nproc)
    run_dir = launch(nproc, task, num_envs, iterations, device, scratch, overrides, threads)
    rows = read_rows(run_dir / "progress.csv")
    rate, timed = steady_rate(rows, warmup)
    target_steps, target_s = time_to_success(rows, target) if target is not None else (None, None)
    first_gpu = torch.device("cuda:0" if device == "cuda" else "cpu")
    return {
        "task": task, "device": device_name(first_gpu), "backend": "warp" if device == "cuda" else "mujoco",
        "world_size": nproc, "num_envs_per_rank": num_envs, "num_envs_total": nproc * num_envs,
        "train_steps_per_s": round(rate, 1), "train_steps_per_s_per_rank": round(rate / nproc, 1),
        "iterations": iterations, "iterations_run": len(rows), "iterations_timed": timed, "threads_per_rank": threads,
        "target_training_success": target, "env_steps_to_target": target_steps, "wall_s_to_target": target_s,
        "overrides": overrides, "command": command, "versions": versions(),
    }


def with_efficiency(rows: list[dict]) -> list[dict]:
    """Each row's rate per rank over the one-rank rate of the same call (None without one)."""
    single = next((r["train_steps_per_s"] for r in rows if r["world_size"] == 1), None)
    return [{**r, "efficiency": None if single is None else round(r["train_steps_per_s_per_rank"] / single, 3)}
            for r in rows]


def markdown(rows: list[dict]) -> str:
    from dexloco.cli import markdown_table

    def to_target(r: dict) -> str:
        if r["target_training_success"] is None:
            return "-"
        if r["wall_s_to_target"] is None:
            return f"not reached in {r['iterations_run']} it"
        return f"{r['wall_s_to_target'] / 60:.1f} min, {r['env_steps_to_target'] / 1e6:.1f} M steps"

    header = ["device", "backend", "ranks", "envs per rank", "envs in all", "train steps/s", "per rank",
              "efficiency", "to target"]
    return markdown_table(header, [
        [r["device"], r["backend"], r["world_size"], r["num_envs_per_rank"], r["num_envs_total"],
         f"{r['train_steps_per_s']:,.0f}", f"{r['train_steps_per_s_per_rank']:,.0f}",
         "-" if r["efficiency"] is None else f"{100 * r['efficiency']:.0f} %", to_target(r)] for r in rows])


def main(argv: list[str] | None = None) -> int:
    from dexloco.cli import UsageError, announce, check_writable, print_rows, write_rows

    parser = argparse.ArgumentParser(prog="python -m dexloco.scaling", description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="confined_hier")
    parser.add_argument("--nproc", type=int, nargs="+", default=[1, 2], help="rank counts to measure")
    parser.add_argument("--num-envs", type=int, default=4096, help="envs per rank")
    parser.add_argument("--iterations", type=int, default=30, help="PPO iterations per run")
    parser.add_argument("--warmup", type=int, default=3, help="first iterations left out of the rate")
    parser.add_argument("--target-success", type=float, metavar="F",
                        help="also report the time until the training success rate (mean of the last "
                             f"{SUCCESS_WINDOW} iterations) first reaches F, in (0, 1]")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", choices=["cuda", "cpu"])
    parser.add_argument("--threads-per-rank", type=int, metavar="K",
                        help="CPU only: physics and torch threads of each rank (default: cores // ranks)")
    parser.add_argument("--out", help="write the rows as JSON here (and a .md beside it)")
    parser.add_argument("--keep", metavar="DIR", help="keep the runs' directories under DIR (new or empty) "
                                                      "instead of a scratch directory")
    parser.add_argument("overrides", nargs="*", help="train.py overrides for every run (env keys, train.KEY)")
    args = parser.parse_args(argv)
    command = "python -m dexloco.scaling " + shlex.join(sys.argv[1:] if argv is None else argv)
    if min(args.nproc) < 1 or args.num_envs < 1 or args.warmup < 0:
        parser.error("--nproc and --num-envs must be positive, --warmup non-negative")
    if args.iterations <= args.warmup:
        parser.error(f"--iterations ({args.iterations}) must exceed --warmup ({args.warmup})")
    if args.target_success is not None and not 0 < args.target_success <= 1:
        parser.error(f"--target-success must lie in (0, 1], got {args.target_success}")
    if args.out and not args.out.endswith(".json"):
        parser.error(f"--out must be a .json path, got {args.out!r}")
    if args.out:
        try:
            check_writable(Path(args.out), "--out")
        except UsageError as exc:
            parser.error(str(exc))
    if args.device == "cuda":
        if not torch.cuda.is_available():
            parser.error("--device cuda asked for, but no CUDA device is available (use --device cpu)")
        if max(args.nproc) > torch.cuda.device_count():
            parser.error(f"--nproc {max(args.nproc)} needs as many GPUs; this machine has {torch.cuda.device_count()}")
    for word in args.overrides:
        key, sep, _ = word.partition("=")
        if not sep:
            parser.error(f"overrides are key=value, got {word!r}")
        if key in SET_HERE:
            parser.error(f"{key}= is set by dexloco.scaling itself: {SET_HERE[key]}")
    if args.threads_per_rank is not None and (args.device != "cpu" or args.threads_per_rank < 1):
        parser.error("--threads-per-rank is a positive count, for --device cpu")
    keep = Path(args.keep) if args.keep else None
    if keep is not None and (keep.is_file() or (keep.is_dir() and any(keep.iterdir()))):
        parser.error(f"--keep {keep} must be a new or empty directory")
    out = Path(args.out) if args.out else None
    rows: list[dict] = []
    start = time.perf_counter()
    with (contextlib.nullcontext(str(keep)) if keep else tempfile.TemporaryDirectory(prefix="dexloco_scaling_")) as scratch:
        for k, n in enumerate(args.nproc):
            announce(k, len(args.nproc), start, f"{n} rank(s) x {args.num_envs} envs on {args.device}")
            try:
                rows.append(measure(n, args.task, args.num_envs, args.iterations, args.warmup, args.device,
                                    args.overrides, Path(scratch), args.target_success, command,
                                    args.threads_per_rank))
            except (RuntimeError, ValueError) as exc:  # what was measured before stays written
                print(f"error: {exc}", file=sys.stderr)
                return 1
            rows = with_efficiency(rows)
            if out:
                write_rows(out, rows, markdown)
    print_rows(out, rows, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
