"""torchrun support without NCCL: contexts, per-rank seeds and terrains, and a two-rank CPU run over gloo
(rank-0-only writing, the world size in the config, env steps over all ranks)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest
import torch

from cfg.base import EVAL_SEED_OFFSET
from dexloco import registry
from dexloco.cli import RunConfig
from dexloco.distributed import DistContext, context_from_env, rank_device, rank_seeds
from envs.confined import terrain_for
from tests.conftest import ROOT


def test_context_from_torchrun_variables():
    assert context_from_env({}) == DistContext(0, 0, 1)
    ctx = context_from_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "3"})
    assert ctx.distributed and not ctx.is_main and ctx.rank == 3
    with pytest.raises(ValueError, match="bad torchrun environment"):
        context_from_env({"WORLD_SIZE": "2", "RANK": "2"})


def test_ranks_get_distinct_seeds_and_terrains():
    world = 4
    seeds = [rank_seeds(0, 0, DistContext(r, r, world)) for r in range(world)]
    assert len({s for s, _ in seeds}) == world and len({t for _, t in seeds}) == world
    assert all(t < EVAL_SEED_OFFSET for _, t in seeds)
    cfgs = [registry.make_env_cfg("confined_hier", num_envs=6, **{"terrain.seed": t}) for _, t in seeds[:2]]
    a, b = terrain_for(cfgs[0]), terrain_for(cfgs[1])
    assert not torch.equal(a.pyramids, b.pyramids)
    with pytest.raises(ValueError, match="evaluation seeds"):
        rank_seeds(0, EVAL_SEED_OFFSET - 5, DistContext(0, 0, 2))


def test_run_config_records_world_size():
    spec = registry.get("confined_hier")
    run = RunConfig("confined_hier", spec.env_cfg(), spec.train_cfg(), world_size=8, command="torchrun ...")
    back = RunConfig.from_json(run.to_json(), "test")
    assert back.world_size == 8 and back.env == run.env and back.train == run.train


def test_a_rank_without_its_gpu_is_refused(monkeypatch):
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match="needs cuda:1"):
        rank_device(DistContext(1, 1, 2), "cuda")
    assert rank_device(DistContext(1, 1, 2), "cpu") == "cpu", "CPU ranks go over gloo"


def test_torchrun_on_cpu_trains_with_rank_zero_writing(tmp_path):
    """Two CPU ranks through rsl-rl's distributed PPO (gloo in place of NCCL)."""
    args = ["task=confined_hier", "device=cpu", "num_envs=4", "max_iterations=2", "train.num_steps_per_env=8",
            "sim.threads=1", f"log_root={tmp_path}"]
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                          str(ROOT / "train.py"), *args], capture_output=True, text=True, env=env, timeout=600,
                         cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    seeds = set(re.findall(r"rank \d/2 on cpu: num_envs=4 per rank \(8 in all\), terrain seed (\d+)", res.stdout))
    assert len(seeds) == 2, res.stdout[-3000:]
    assert res.stdout.count("Synchronizing parameters for rank") == 2, "both ranks entered rsl-rl's distributed PPO"
    assert res.stdout.count("[train] it 2/2") == 1, "rank 0 alone reports progress"
    runs = list((tmp_path / "confined_hier").iterdir())
    assert len(runs) == 1, "rank 0 alone writes a run directory"
    cfg = json.loads((runs[0] / "config.json").read_text())
    assert cfg["world_size"] == 2 and cfg["env"]["num_envs"] == 4
    rows = (runs[0] / "progress.csv").read_text().strip().splitlines()[1:]
    assert [int(r.split(",")[1]) for r in rows] == [64, 128], "env steps count every rank's envs"
    assert torch.load(runs[0] / "model_1.pt", weights_only=False)["infos"]["env_steps"] == 128
