"""How much of MuJoCo-Warp's contact and constraint pools the confined task really uses.

    python -m dexloco.pool_usage --num-envs 64 --steps 400 --out results/pool_usage.json

MuJoCo-Warp allocates its pools up front: ``nconmax`` contacts per world, pooled over all worlds
(``nconmax × num_envs`` in all, shared by the broadphase's candidate pairs and the narrowphase's
contacts), and ``njmax`` constraint rows for each world on its own. Kernels and memory scale with
both, so ``sim.nconmax`` / ``sim.njmax`` are sized from what rollouts on hard terrain use, in three
regimes: the shipped hierarchical policy (crouching under ceilings, brushing pyramids), random
actions (stumbles and falls, which reset), and random actions with falls not ending the episode
(robots tumbling and lying among the pyramids: the worst case). The run uses the Warp backend on
the chosen device and reports the peaks next to the configured sizes and the margin between them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from cfg.base import EVAL_SEED_OFFSET, SimCfg

REGIMES = ("policy", "random", "tumble")
NO_FALL_END = {"termination.min_trunk_height": -1.0, "termination.min_up_z": -2.0}


def measure(regime: str, checkpoint: str, num_envs: int, steps: int, device: str, seed: int = 0) -> dict:
    """Peak pool use over ``steps`` env steps of one regime (see the module docstring)."""
    from dexloco import registry
    from dexloco.cli import eval_env_cfg, load_checkpoint, make_policy
    from dexloco.provenance import device_name

    if regime not in REGIMES:
        raise ValueError(f"regime must be one of {REGIMES}, got {regime!r}")
    ckpt, run = load_checkpoint(checkpoint)
    over = {"num_envs": num_envs, "terrain.levels": json.dumps({"hard": 1.0}), "terrain.file": "",
            "terrain.seed": EVAL_SEED_OFFSET + seed, "sim.backend": "warp", "sim.cuda_graph": False,
            **(NO_FALL_END if regime == "tumble" else {})}
    env = registry.make_env(run.task, cfg=eval_env_cfg(run.env, over), device=device)
    base = env.unwrapped
    sim = base.sim
    policy = make_policy(env, run, ckpt, device)[0] if regime == "policy" else None
    gen = torch.Generator(device=base.device).manual_seed(seed)
    scale = 3.0 if regime == "tumble" else 1.5
    contacts, candidates, rows, world_contacts = (torch.zeros((), dtype=torch.long, device=base.device)
                                                  for _ in range(4))
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(steps):
            actions = policy(obs) if policy is not None else scale * torch.randn(
                num_envs, 12, device=base.device, generator=gen)
            obs, _, _, _ = env.step(actions)
            usage = sim.pool_usage()
            contacts = torch.maximum(contacts, usage["contacts"])
            candidates = torch.maximum(candidates, usage["broadphase_pairs"])
            rows = torch.maximum(rows, usage["max_rows_one_world"])
            world_contacts = torch.maximum(world_contacts, usage["max_contacts_one_world"])
    sim.raise_on_overflow()
    pooled = max(int(contacts), int(candidates)) / num_envs
    return {"regime": regime, "task": run.task, "device": device_name(base.device), "backend": "warp",
            "num_envs": num_envs, "steps": steps,
            "peak_contacts_per_world_pooled": round(int(contacts) / num_envs, 3),
            "peak_broadphase_pairs_per_world_pooled": round(int(candidates) / num_envs, 3),
            "peak_contacts_one_world": int(world_contacts), "peak_constraint_rows_one_world": int(rows),
            "nconmax": sim.pools.nconmax, "njmax": sim.pools.njmax,
            "nconmax_margin": round(sim.pools.nconmax / max(pooled, 1e-9), 2),
            "njmax_margin": round(sim.pools.njmax / max(int(rows), 1), 2)}


def markdown(rows: list[dict]) -> str:
    from dexloco.cli import markdown_table

    header = ["regime", "envs × steps", "contacts / world (pooled peak)", "broadphase pairs / world",
              "contacts, one world", "constraint rows, one world", "nconmax (margin)", "njmax (margin)"]
    return markdown_table(header, [
        [r["regime"], f"{r['num_envs']} × {r['steps']}", r["peak_contacts_per_world_pooled"],
         r["peak_broadphase_pairs_per_world_pooled"], r["peak_contacts_one_world"], r["peak_constraint_rows_one_world"],
         f"{r['nconmax']} ({r['nconmax_margin']}×)", f"{r['njmax']} ({r['njmax_margin']}×)"] for r in rows])


def main(argv: list[str] | None = None) -> int:
    from dexloco.cli import announce, shipped_checkpoint, write_rows

    parser = argparse.ArgumentParser(prog="python -m dexloco.pool_usage", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default=str(shipped_checkpoint("confined_hier") or ""),
                        help="the policy of the 'policy' regime (default: the shipped confined_hier one)")
    parser.add_argument("--regimes", nargs="+", default=list(REGIMES), choices=REGIMES)
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", help="write the rows as JSON here (and a .md beside it)")
    args = parser.parse_args(argv)
    if args.num_envs < 1 or args.steps < 1:
        parser.error("--num-envs and --steps must be positive")
    if not Path(args.checkpoint).is_file():
        parser.error(f"checkpoint not found: {args.checkpoint}")
    rows = []
    start = time.perf_counter()
    for k, regime in enumerate(args.regimes):
        announce(k, len(args.regimes), start, f"{regime}: {args.num_envs} envs × {args.steps} steps")
        rows.append(measure(regime, args.checkpoint, args.num_envs, args.steps, args.device))
    defaults = SimCfg()
    print(markdown(rows) + f"\nconfigured defaults: sim.nconmax={defaults.nconmax} sim.njmax={defaults.njmax}")
    if args.out:
        write_rows(Path(args.out), rows, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
