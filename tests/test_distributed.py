"""torchrun support without NCCL: contexts, per-rank seeds and terrains, a two-rank CPU run over gloo
(rank-0-only writing, the world size in the config, env steps over all ranks) and the scaling table."""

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
from dexloco.scaling import main as scaling_main
from dexloco.scaling import read_rows, steady_rate, time_to_success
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
    assert res.stdout.count("[train] ranks in step at iteration 2") == 1, res.stdout[-3000:]
    runs = list((tmp_path / "confined_hier").iterdir())
    assert len(runs) == 1, "rank 0 alone writes a run directory"
    cfg = json.loads((runs[0] / "config.json").read_text())
    assert cfg["world_size"] == 2 and cfg["env"]["num_envs"] == 4
    rows = (runs[0] / "progress.csv").read_text().strip().splitlines()[1:]
    assert [int(r.split(",")[1]) for r in rows] == [64, 128], "env steps count every rank's envs"
    assert torch.load(runs[0] / "model_1.pt", weights_only=False)["infos"]["env_steps"] == 128


def test_progress_rows_give_the_steady_rate_and_the_time_to_a_success_rate(tmp_path):
    csv = tmp_path / "progress.csv"
    csv.write_text("iteration,env_steps,wall_s,success_rate\n0,100,9.0,0.0\n1,200,10.0,0.5\n2,300,10.5,0.7\n"
                   "3,400,11.0,0.9\n")
    rows = read_rows(csv)
    assert steady_rate(rows, 1) == (150.0, 3)  # 300 steps in the 2 s after the compile-heavy first row
    assert steady_rate(rows, 0) == (400 / 11.0, 4)
    with pytest.raises(ValueError, match="need more than --warmup=4"):
        steady_rate(rows, 4)
    assert time_to_success(rows, 0.6, window=2) == (300.0, 10.5)  # the mean of 0.5 and 0.7
    assert time_to_success(rows, 0.6, window=1) == (300.0, 10.5)
    assert time_to_success(rows, 0.9, window=2) == (None, None), "0.8 at the end: never reached"


@pytest.mark.parametrize("args, message", [
    (["--iterations", "3", "--warmup", "3"], "must exceed --warmup"),
    (["--out", "scaling.csv"], "must be a .json path"),
    (["--nproc", "0"], "must be positive"),
    (["--target-success", "1.5"], "must lie in (0, 1]"),
    (["num_envs=8"], "num_envs= is set by dexloco.scaling itself: use --num-envs"),
    (["--keep", str(ROOT)], "must be a new or empty directory"),
])
def test_scaling_refuses_bad_arguments(args, message, tmp_path):
    res = subprocess.run([sys.executable, "-m", "dexloco.scaling", "--device", "cpu", *args], capture_output=True,
                         text=True, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert res.returncode == 2 and message in res.stderr.strip().splitlines()[-1], res.stderr
    assert not any(tmp_path.iterdir()), "nothing written"


def test_scaling_table_runs_one_and_two_cpu_ranks(tmp_path):
    out = tmp_path / "scaling.json"
    assert scaling_main(["--device", "cpu", "--nproc", "1", "2", "--num-envs", "4", "--iterations", "3",
                         "--warmup", "1", "--target-success", "1.0", "--out", str(out),
                         "--keep", str(tmp_path / "runs"), "train.num_steps_per_env=8"]) == 0
    rows = json.loads(out.read_text())
    assert [(r["world_size"], r["num_envs_total"]) for r in rows] == [(1, 4), (2, 8)]
    assert all(r["train_steps_per_s"] > 0 and r["iterations_run"] == 3 and r["iterations_timed"] == 2
               and r["backend"] == "mujoco" for r in rows)
    assert rows[0]["efficiency"] == 1.0 and rows[0]["command"].startswith("python -m dexloco.scaling --device cpu")
    assert all(r["wall_s_to_target"] is None for r in rows), "no policy succeeds everywhere in 3 iterations"
    assert rows[1]["train_steps_per_s_per_rank"] == pytest.approx(rows[1]["train_steps_per_s"] / 2, abs=0.1)
    assert rows[1]["threads_per_rank"] == max(1, (os.cpu_count() or 1) // 2)
    assert "| 2 | 4 | 8 |" in out.with_suffix(".md").read_text()
    assert "not reached in 3 it" in out.with_suffix(".md").read_text()
    kept = sorted(p.parent.name.rsplit("_", 1)[-1] for p in (tmp_path / "runs").glob("confined_hier/*/progress.csv"))
    assert kept == ["1", "2"], "--keep holds both runs' directories"
