"""torchrun support without NCCL: contexts, per-rank seeds and terrains, rank-0-only writing."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from cfg.base import EVAL_SEED_OFFSET
from dexloco import registry
from dexloco.cli import RunConfig
from dexloco.distributed import DistContext, context_from_env, rank_seeds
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


def test_a_rank_without_its_gpu_fails_before_writing(tmp_path):
    env = {**os.environ, "WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "1"}
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), "task=confined_hier", f"log_root={tmp_path}"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode != 0 and "needs cuda:1" in res.stderr
    assert list(tmp_path.iterdir()) == []
