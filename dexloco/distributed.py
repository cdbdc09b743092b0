"""Multi-GPU training with torchrun and rsl-rl's distributed PPO.

    torchrun --nproc_per_node=N train.py task=confined_hier num_envs=4096

``num_envs`` is **per rank**: N ranks simulate N × num_envs environments together, each rank on
``cuda:<LOCAL_RANK>`` with its own terrains. rsl-rl averages the gradients over ranks (NCCL).
Terrain seeds are spread so that no two ranks share one and none reaches the evaluation seeds;
rank 0 alone writes the run directory (config, events, progress, checkpoints). Every checkpoint
interval and at the end the ranks' networks are compared (:class:`RankSyncCheck`).

``device=cpu`` runs the ranks as CPU processes whose all-reduces go over gloo instead (a machine
without GPUs, and the tests of this path).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from cfg.base import EVAL_SEED_OFFSET

RANK_SEED_STRIDE = 10_007  # terrain and sampling seeds of rank r: seed + r · stride


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def context_from_env(environ: dict[str, str] | None = None) -> DistContext:
    """The torchrun variables (WORLD_SIZE, RANK, LOCAL_RANK); a single process without them."""
    env = os.environ if environ is None else environ
    try:
        world = int(env.get("WORLD_SIZE", "1"))
        rank = int(env.get("RANK", "0"))
        local = int(env.get("LOCAL_RANK", "0"))
    except ValueError as exc:
        raise ValueError(f"bad torchrun environment: {exc}") from None
    if world < 1 or not 0 <= rank < world or not 0 <= local < world:
        raise ValueError(f"bad torchrun environment: RANK={rank} LOCAL_RANK={local} WORLD_SIZE={world}")
    return DistContext(rank, local, world)


def rank_seeds(seed: int, terrain_seed: int, ctx: DistContext) -> tuple[int, int]:
    """(sampling seed, terrain seed) of this rank; distinct across ranks, below the eval seeds."""
    offset = ctx.rank * RANK_SEED_STRIDE
    terrain = terrain_seed + offset
    if ctx.world_size > 1 and terrain_seed + (ctx.world_size - 1) * RANK_SEED_STRIDE >= EVAL_SEED_OFFSET:
        raise ValueError(f"terrain.seed={terrain_seed} with {ctx.world_size} ranks would reach the evaluation seeds")
    return seed + offset, terrain


def rank_device(ctx: DistContext, requested: str) -> str:
    """cuda:<LOCAL_RANK> for each rank, as rsl-rl requires; ``cpu`` stays CPU (gloo)."""
    if not ctx.distributed or requested == "cpu":
        return requested
    import torch

    if torch.cuda.device_count() <= ctx.local_rank:
        raise ValueError(f"torchrun rank {ctx.rank} needs cuda:{ctx.local_rank}, but this machine has "
                         f"{torch.cuda.device_count()} CUDA devices")
    return f"cuda:{ctx.local_rank}"


def init_cpu_group(ctx: DistContext) -> dict[str, int]:
    """Join the gloo process group of CPU ranks; returns rsl-rl's ``multi_gpu`` config.

    rsl-rl's own set-up is NCCL on cuda:<LOCAL_RANK> only; its PPO all-reduces work unchanged
    over gloo on CPU tensors."""
    import torch.distributed as dist

    dist.init_process_group(backend="gloo", rank=ctx.rank, world_size=ctx.world_size)
    return {"global_rank": ctx.rank, "local_rank": ctx.local_rank, "world_size": ctx.world_size}


def any_rank(flag: bool) -> bool:
    """Whether ``flag`` is true on any rank (itself outside a process group). Decisions that end
    the loop must be taken together: a rank that leaves alone leaves the others waiting in an
    all-reduce."""
    import torch
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        return flag
    device = "cuda" if dist.get_backend() == "nccl" else "cpu"  # nccl reduces only CUDA tensors
    value = torch.tensor([int(flag)], device=device)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item())


def rank_spread(tensors: Iterable) -> float:
    """The largest difference between ranks in any element of ``tensors`` (0.0 outside a process
    group). Ranks that train in step hold bitwise the same networks: every all-reduce hands each
    the same sum. Reads the result back to the host, so call it between iterations."""
    import torch
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        return 0.0
    on_host = dist.get_backend() != "nccl"  # nccl reduces only CUDA tensors, gloo here host ones
    high = torch.cat([t.detach().reshape(-1).to("cpu" if on_host else t.device, torch.float64) for t in tensors])
    low = high.clone()
    dist.all_reduce(high, op=dist.ReduceOp.MAX)
    dist.all_reduce(low, op=dist.ReduceOp.MIN)
    return float((high - low).max()) if high.numel() else 0.0


class RankSyncCheck:
    """Iteration callback of a distributed run: every ``every`` iterations (the checkpoint
    interval) and at ``last``, compares the ranks' actors and critics, normaliser statistics
    included, and says whether they are still in step. Ranks that drift apart (a reduction
    missed, a non-deterministic kernel) would otherwise train on silently, each its own policy,
    while rank 0 alone is saved."""

    def __init__(self, every: int, last: int, say: Callable = print) -> None:
        self.every, self.last, self.say = every, last, say

    def __call__(self, runner, it: int, loss_dict: dict, stats_dict: dict) -> None:
        if (it + 1) % self.every and it + 1 != self.last:
            return
        alg = runner.alg
        spread = rank_spread([*alg.actor.state_dict().values(), *alg.critic.state_dict().values()])
        if spread == 0.0:
            self.say(f"[train] ranks in step at iteration {it + 1}", flush=True)
        else:
            self.say(f"[train] warning: ranks out of step at iteration {it + 1}: networks differ by up to "
                     f"{spread:.3g}; rank 0's is the one saved", flush=True)


def leave_group() -> None:
    """Destroy the process group, if any (torch warns about one left at exit)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
