"""train.py under torchrun with every rank on one GPU: what one GPU can show of two or more
ranks training together before a machine with several GPUs is lent (issue 10).

    torchrun --standalone --nproc_per_node=2 results/shared_gpu_ranks/train_shared_gpu.py \
        task=confined_hier num_envs=4096 max_iterations=60

train.py gives rank r ``cuda:<LOCAL_RANK>`` and rsl-rl joins NCCL there; with one GPU rank 1 has
no device of its own, so this harness puts every rank on ``cuda:0`` and joins the process group
over ``SHARED_GPU_BACKEND`` (``gloo`` by default; ``nccl`` refuses two ranks on one device, which
the run log records). Everything after the set-up is train.py's and rsl-rl's: the parameter
broadcast, each rank's own terrains and seeds, DevicePPO's all-reduced gradients and KL, the
normaliser's all-reduced statistics, rank 0 alone writing. ``device=cpu`` leaves train.py's own
gloo set-up in place (a check of this file on a machine without CUDA).

At the first iteration, every 20th and the last, each rank hashes its actor and critic (weights
and normaliser buffers) and its terrains; rank 0 gathers the hashes and prints one line:

    [shared-gpu] it 60: model state identical on 2 ranks: True; terrains distinct: True; ...

Ranks that trained in step hold bitwise the same networks (the all-reduce hands every rank the
same sum); a rank that skipped a reduction or broadcast would differ from the first update on.
train.py has since gained the same comparison of the networks (dexloco.distributed.RankSyncCheck,
at each checkpoint interval); these hashes, which the H200 run used, also compare the terrains.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402

import train  # noqa: E402
from dexloco.distributed import DistContext, context_from_env  # noqa: E402

BACKEND = os.environ.get("SHARED_GPU_BACKEND", "gloo")
REPORT_EVERY = 20


def _digest(tensors) -> str:
    h = hashlib.sha256()
    for t in tensors:
        h.update(t.detach().to("cpu", copy=True).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def _shared_device(ctx: DistContext, requested: str) -> str:
    return requested if requested == "cpu" else "cuda:0"


def _shared_gpu_group(runner) -> None:
    ctx = context_from_env()
    if runner.device == "cpu":
        _own_set_up(runner)
        return
    torch.cuda.set_device(0)
    dist.init_process_group(BACKEND, rank=ctx.rank, world_size=ctx.world_size)
    runner.is_distributed = True
    runner.gpu_world_size, runner.gpu_global_rank, runner.gpu_local_rank = ctx.world_size, ctx.rank, ctx.local_rank
    runner.cfg["multi_gpu"] = {"global_rank": ctx.rank, "local_rank": ctx.local_rank, "world_size": ctx.world_size}


def _report(runner, it: int, loss_dict: dict, stats_dict: dict) -> None:
    last = it + 1 == runner.current_learning_iteration_end
    if not (it == runner.first_reported_it or (it + 1) % REPORT_EVERY == 0 or last):
        return
    alg, env = runner.alg, runner.env.unwrapped
    mine = {"model": _digest([*alg.actor.state_dict().values(), *alg.critic.state_dict().values()]),
            "terrain": _digest([env.terrain.pyramids, env.terrain.mask]),
            "lr": float(alg.learning_rate), "return": float(env.episode_stats.floats().get("Episode/return", 0.0))}
    every = [None] * dist.get_world_size()
    dist.all_gather_object(every, mine)
    if dist.get_rank() == 0:
        models, terrains = {r["model"] for r in every}, {r["terrain"] for r in every}
        print(f"[shared-gpu] it {it + 1}: model state identical on {len(every)} ranks: {len(models) == 1}; "
              f"terrains distinct: {len(terrains) == len(every)}; learning rates {[r['lr'] for r in every]}; "
              f"episode returns {[round(r['return'], 3) for r in every]}; model {sorted(models)}", flush=True)


_init = train.CheckpointingRunner.__init__
_own_set_up = train.CheckpointingRunner._configure_multi_gpu
_learn = train.CheckpointingRunner.learn


def _init_with_report(self, *args, **kwargs) -> None:
    _init(self, *args, **kwargs)
    if self.is_distributed:
        self.iteration_callbacks.append(_report)


def _learn_with_bounds(self, num_learning_iterations: int, *args, **kwargs):
    start = 0 if self.current_learning_iteration is None else self.current_learning_iteration + 1  # as rsl-rl's
    self.first_reported_it, self.current_learning_iteration_end = start, start + num_learning_iterations
    return _learn(self, num_learning_iterations, *args, **kwargs)


train.rank_device = _shared_device
train.CheckpointingRunner._configure_multi_gpu = _shared_gpu_group
train.CheckpointingRunner.__init__ = _init_with_report
train.CheckpointingRunner.learn = _learn_with_bounds

if __name__ == "__main__":
    train.run_main(train.main)
