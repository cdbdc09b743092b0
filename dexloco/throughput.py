"""Throughput benchmark: simulation alone, the env step, and the whole PPO training loop.

    python -m dexloco.throughput --task confined_hier --num-envs 1024 4096 8192 --out results/throughput.json

For each size it builds the task on hard terrain, then times (1) the decimated physics step
alone (CUDA graph on GPU), (2) ``env.step`` with random actions (physics, contacts,
observations, rewards, planner, resets), (3) rsl-rl's ``OnPolicyRunner.learn`` (rollout + PPO
update), the planner's share of the env step, and (in a separate pass) the shares of a training
iteration spent in env steps, PPO updates and the rest. Timings synchronise the device only
around each timed block. Prints a table and writes JSON rows with the device name and versions.
Each of several sizes is measured in a process of its own, so that no size's memory figure
counts what an earlier one left: 8192 envs after 1024 and 4096 once read 2.59 GB, after 16384
4.66 GB, against 2.25 GB alone. The causes were reference cycles that kept each env until a full
collection, and a cuBLAS workspace for each stream of each runner; both are gone: 8192 after
16384 in one process now reads 2.21 GB on an H200, within the 2.17–2.25 GB it reads alone
(docs/performance.md, sixty-sixth session), but torch still keeps one workspace (0.1 GB).

    python -m dexloco.throughput --graph-parity 512 --out results/graph_parity.json

checks instead that the env step replayed as a CUDA graph computes what eager steps compute
(:func:`graph_parity`).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from dexloco.provenance import device_name, versions


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def gpu_mem_gb(device: torch.device) -> float | None:
    """GPU memory the task holds: Warp's live allocations (model, data, contact pools) plus torch's
    peak since the last ``reset_peak_memory_stats``; None off CUDA.

    Both figures are per allocator, so sizes measured one after another in a process do not
    see each other's cached blocks (the device's used-memory delta did, and went negative); they
    do see what an earlier size left allocated, which is why ``main`` gives each size a process.
    """
    if device.type != "cuda":
        return None
    import warp as wp

    wp_device = f"cuda:{device.index or 0}"
    warp_bytes = wp.get_mempool_used_mem_current(wp_device) if wp.is_mempool_enabled(wp_device) else 0
    return round((warp_bytes + torch.cuda.max_memory_allocated(device)) / 2**30, 3)


def _timed(fn, steps: int, device: torch.device) -> float:
    _sync(device)
    start = time.perf_counter()
    for _ in range(steps):
        fn()
    _sync(device)
    return time.perf_counter() - start


def _as_graph(fn, device: torch.device):
    """``fn`` captured as a CUDA graph (after one eager call); returns the replay."""
    from dexloco.cuda_graph import capturing

    fn()
    graph = torch.cuda.CUDAGraph()
    with capturing(graph, device):
        fn()
    return graph.replay


def loop_split(runner, iterations: int, device: torch.device) -> dict[str, float]:
    """Shares of a training iteration's time: the env steps, the PPO updates, and the rest (the
    policy's actions, rollout storage, rsl-rl's bookkeeping).

    A separate pass from the timed one, since it synchronises the device around every env step
    and every update, which a host-bound loop pays for; the shares are what it is for.
    """
    spent = {"env_step": 0.0, "ppo_update": 0.0}

    def timed(name: str, fn):
        def wrapper(*args, **kwargs):
            _sync(device)
            start = time.perf_counter()
            result = fn(*args, **kwargs)
            _sync(device)
            spent[name] += time.perf_counter() - start
            return result
        return wrapper

    # instance attributes shadow the methods; object.__setattr__ because env wrappers forward
    # attribute writes to the env they wrap, whose step would then call the wrapper's in a loop
    patched = [(runner.env, "step", "env_step"), (runner.alg, "update", "ppo_update")]
    for obj, method, name in patched:
        object.__setattr__(obj, method, timed(name, getattr(obj, method)))
    try:
        total = _timed(lambda: runner.learn(iterations), 1, device)
    finally:
        for obj, method, _ in patched:
            vars(obj).pop(method)
    shares = {name: round(t / total, 4) for name, t in spent.items()}
    shares["other"] = round(1.0 - sum(shares.values()), 4)
    return shares


def measure(task: str, num_envs: int, device: str, sim_steps: int, env_steps: int, train_iterations: int,
            level: str = "hard", train_overrides: dict | None = None, env_overrides: dict | None = None) -> dict:
    from rsl_rl.runners import OnPolicyRunner

    from dexloco import registry

    env = registry.make_env(task, num_envs, device,
                            overrides={"terrain.levels": json.dumps({level: 1.0}), **(env_overrides or {})})
    base = env.unwrapped
    dev = base.device
    sim = base.sim
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    sim.step()  # capture the graph outside the timing
    sim_time = _timed(sim.step, sim_steps, dev)
    for _ in range(5):  # warm-up, and on CUDA the env step's graph capture
        env.step(torch.zeros(num_envs, 12, device=dev))
    actions = 0.3 * torch.randn(num_envs, 12, device=dev)
    env_time = _timed(lambda: env.step(actions), env_steps, dev)
    graphed = base._graphed is not None and base._graphed.active
    planner = base.command_manager
    planner_time = 0.0
    if planner.uses_planner:
        ids = planner.slot_ids(0)
        replan = lambda: planner._replan(base, ids)  # noqa: E731
        if graphed:
            replan = _as_graph(replan, dev)  # timed as the env step runs it: inside a graph
        planner_time = _timed(replan, env_steps, dev)
    train_cfg = registry.make_train_cfg(task, train_overrides or {})
    runner = OnPolicyRunner(env, train_cfg, log_dir=None, device=str(dev))
    runner.learn(1)  # warm-up: allocations, first update
    _sync(dev)
    start = time.perf_counter()
    runner.learn(train_iterations)
    _sync(dev)
    train_time = time.perf_counter() - start
    split = loop_split(runner, train_iterations, dev)
    train_steps = train_iterations * train_cfg["num_steps_per_env"] * num_envs
    row = {
        "task": task, "level": level, "device": device_name(dev), "backend": base.backend, "num_envs": num_envs,
        "sim_steps_per_s": round(sim_steps * num_envs / sim_time, 1),
        "physics_steps_per_s": round(sim_steps * num_envs * sim.decimation / sim_time, 1),
        "env_steps_per_s": round(env_steps * num_envs / env_time, 1),
        "train_steps_per_s": round(train_steps / train_time, 1),
        "planner_share_of_env_step": round(planner_time / env_time, 4),
        "train_loop_split": split,
        "gpu_mem_gb": gpu_mem_gb(dev),
        "torch_peak_mem_gb": round(torch.cuda.max_memory_allocated(dev) / 2**30, 3) if dev.type == "cuda" else None,
        "solver_iterations": int(sim.mj_model.opt.iterations), "decimation": sim.decimation,
        "train_overrides": train_overrides or {}, "env_overrides": env_overrides or {},
        "env_step_cuda_graph": graphed,
        "ppo_update": ppo_update_mode(train_cfg["algorithm"]),
        "ppo_update_cuda_graph": bool(getattr(runner.alg, "graph_active", False)),
        "policy_step_cuda_graph": bool(getattr(runner.alg, "act_graph_active", False)),
        "torch_compile_mode": train_cfg.get("torch_compile_mode"),
        "torch_threads": torch.get_num_threads(),
        "versions": versions(),
    }
    sim.raise_on_overflow()
    return row


def graph_parity(task: str, num_envs: int, device: str, steps: int = 60, seed: int = 5) -> dict:
    """How far the env step replayed as a CUDA graph drifts from eager stepping.

    Three envs with one seed and one action sequence: one graphed, two eager. Observation noise
    is off, so random draws happen only at resets, and envs that any of the three reset are left
    out. The two eager runs give the floor: MuJoCo-Warp's atomic adds make GPU physics differ in
    the last bits from run to run, and those bits grow over a rollout. A graph that replays the
    step correctly lands near that floor; one that reads stale state lands far above it.
    """
    from dexloco import registry

    def rollout(graph: bool) -> dict:
        env = registry.make_env(task, num_envs, device, seed=seed, **{"observations.noise": False,
                                                                     "sim.backend": "warp", "sim.cuda_graph": graph})
        base = env.unwrapped
        gen = torch.Generator(device=base.device).manual_seed(seed)
        reset = torch.zeros(num_envs, dtype=torch.bool, device=base.device)
        rewards = []
        for _ in range(steps):
            obs, rew, done, _ = env.step(0.3 * torch.randn(num_envs, 12, device=base.device, generator=gen))
            reset |= done.bool()
            rewards.append(rew.mean())
        graphed = base._graphed
        return {"trunk_pos": base.trunk_pos.clone(), "obs": obs["policy"].clone(), "reset": reset,
                "reward_curve": torch.stack(rewards), "graph_active": bool(graphed is not None and graphed.active),
                "graph_failed": graphed.failed if graphed is not None else None}

    runs = {"graph": rollout(True), "eager_a": rollout(False), "eager_b": rollout(False)}
    keep = ~(runs["graph"]["reset"] | runs["eager_a"]["reset"] | runs["eager_b"]["reset"])

    def drift(a: dict, b: dict) -> dict:
        reward = float((a["reward_curve"] - b["reward_curve"]).abs().max())
        if not keep.any():
            return {"trunk_pos_max_m": None, "trunk_pos_mean_m": None, "policy_obs_max": None, "mean_reward_max": reward}
        pos = (a["trunk_pos"] - b["trunk_pos"])[keep].abs()
        return {"trunk_pos_max_m": float(pos.max()), "trunk_pos_mean_m": float(pos.mean()),
                "policy_obs_max": float((a["obs"] - b["obs"])[keep].abs().max()), "mean_reward_max": reward}

    return {"task": task, "device": device_name(runs["graph"]["trunk_pos"].device), "num_envs": num_envs,
            "steps": steps, "graph_active": runs["graph"]["graph_active"], "graph_failed": runs["graph"]["graph_failed"],
            "envs_compared": int(keep.sum()), "graph_vs_eager": drift(runs["graph"], runs["eager_a"]),
            "eager_vs_eager": drift(runs["eager_a"], runs["eager_b"]), "versions": versions()}


def ppo_update_mode(algorithm: dict) -> str:
    """``train.ppo_update`` from the rsl-rl algorithm dict it produced (cfg/base.py)."""
    if algorithm["class_name"] == "PPO":
        return "rsl_rl"
    return "cuda_graph" if algorithm.get("cuda_graph") else "eager"


def markdown(rows: list[dict]) -> str:
    from dexloco.cli import markdown_table

    header = ["device", "envs", "sim env-steps/s", "env steps/s", "train steps/s", "planner share",
              "PPO update share of training", "GPU mem (GB)", "env step as a CUDA graph", "PPO update"]
    return markdown_table(header, [
        [r["device"], r["num_envs"], f"{r['sim_steps_per_s']:,.0f}", f"{r['env_steps_per_s']:,.0f}",
         f"{r['train_steps_per_s']:,.0f}", f"{100 * r['planner_share_of_env_step']:.1f} %",
         f"{100 * r['train_loop_split']['ppo_update']:.0f} %" if "train_loop_split" in r else "-",
         r["gpu_mem_gb"] if r["gpu_mem_gb"] is not None else "-", "yes" if r.get("env_step_cuda_graph") else "no",
         _update_label(r)]
        for r in rows])


def _update_label(row: dict) -> str:
    # rows from before train.ppo_update existed ran rsl-rl's own update
    mode = row.get("ppo_update", "rsl_rl")
    if mode == "cuda_graph" and not row.get("ppo_update_cuda_graph"):
        mode = "cuda_graph (ran op by op)"
    compiled = row.get("torch_compile_mode")
    return f"{mode}, torch.compile {compiled}" if compiled else mode


def _measure_in_own_process(args: argparse.Namespace, num_envs: int) -> dict:
    """``measure`` of one size in a child process with the same options, its row read back."""
    with tempfile.TemporaryDirectory() as tmp:
        row_file = Path(tmp) / "row.json"
        cmd = [sys.executable, "-m", "dexloco.throughput", "--task", args.task, "--num-envs", str(num_envs),
               "--device", args.device, "--sim-steps", str(args.sim_steps), "--env-steps", str(args.env_steps),
               "--train-iterations", str(args.train_iterations), "--out", str(row_file), *args.overrides]
        done = subprocess.run(cmd, stdout=subprocess.DEVNULL)  # its progress goes to stderr; the table is ours
        if done.returncode != 0:
            raise SystemExit(f"error: measuring {num_envs} envs failed (exit {done.returncode}); "
                             "the sizes before it are kept")
        return json.loads(row_file.read_text())[0]


def main(argv: list[str] | None = None) -> int:
    from dexloco.cli import (UsageError, announce, atomic_write_json, check_writable, parse_kv, print_rows,
                             split_overrides, write_rows)

    parser = argparse.ArgumentParser(prog="python -m dexloco.throughput", description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="confined_hier")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096, 8192])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sim-steps", type=int, default=200)
    parser.add_argument("--env-steps", type=int, default=100)
    parser.add_argument("--train-iterations", type=int, default=3)
    parser.add_argument("--out", help="write the rows as JSON here (and a .md beside it)")
    parser.add_argument("--append", action="store_true", help="add the rows to an existing --out file")
    parser.add_argument("--graph-parity", type=int, metavar="N",
                        help="instead of timing: compare the graphed env step with eager steps at N envs")
    parser.add_argument("overrides", nargs="*", help="config overrides: env keys, or train.KEY for the runner")
    args = parser.parse_args(argv)
    if min(args.num_envs) < 1 or min(args.sim_steps, args.env_steps, args.train_iterations) < 1:
        parser.error("sizes and step counts must be positive")
    from dexloco import registry
    from dexloco.config import ConfigError

    try:  # here, once, rather than in every size's process after the ones before it have run
        _, env_over, train_over = split_overrides(parse_kv(args.overrides), owned=set())
        registry.make_env_cfg(args.task, env_over)
        registry.make_train_cfg(args.task, train_over)
    except (UsageError, ConfigError, registry.UnknownTaskError) as exc:
        parser.error(str(exc))
    out = Path(args.out) if args.out else None
    if out:
        try:
            check_writable(out, "--out")
        except UsageError as exc:
            parser.error(str(exc))
    if args.graph_parity is not None:
        if args.graph_parity < 1:
            parser.error("--graph-parity needs a positive number of envs")
        report = graph_parity(args.task, args.graph_parity, args.device, steps=args.env_steps)
        print(json.dumps(report, indent=2))
        if out:
            atomic_write_json(out, report)
        return 0
    earlier = json.loads(out.read_text()) if (out and args.append and out.exists()) else []
    rows: list[dict] = []
    start = time.perf_counter()
    for k, n in enumerate(args.num_envs):
        announce(k, len(args.num_envs), start, f"{n} envs on {args.device}")
        if len(args.num_envs) == 1:
            rows.append(measure(args.task, n, args.device, args.sim_steps, args.env_steps, args.train_iterations,
                                train_overrides=train_over, env_overrides=env_over))
            print(markdown(rows[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
        else:  # the child prints its row
            rows.append(_measure_in_own_process(args, n))
        if out:  # after every size, so that a run cut short keeps what it measured
            write_rows(out, earlier + rows, markdown)
    print_rows(out, rows, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
