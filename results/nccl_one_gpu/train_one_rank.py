"""train.py on rsl-rl's distributed path with a process group of one rank (NCCL on CUDA, gloo on
CPU): what a single GPU can show of the several-GPU training loop before a machine with several
is lent. rsl-rl treats WORLD_SIZE=1 as one process, so its set-up is replaced by one that joins a
one-rank group; everything after it (parameter broadcast, DevicePPO's all-reduces of gradients
and KL, the stop decision taken over ranks, release of the graphs) runs as it would on rank 0 of
N. Arguments are train.py's.

    python results/nccl_one_gpu/train_one_rank.py task=confined_hier num_envs=4096 max_iterations=60
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402

import train  # noqa: E402
from dexloco.ppo import DevicePPO  # noqa: E402

STORE = Path(tempfile.mkdtemp()) / "store"


def _one_rank_group(runner) -> None:
    backend = "gloo" if runner.device == "cpu" else "nccl"
    dist.init_process_group(backend, init_method=f"file://{STORE}", rank=0, world_size=1)
    if backend == "nccl":
        torch.cuda.set_device(torch.device(runner.device).index or 0)  # "cuda" names cuda:0
    runner.is_distributed = True
    runner.gpu_world_size, runner.gpu_global_rank, runner.gpu_local_rank = 1, 0, 0
    runner.cfg["multi_gpu"] = {"global_rank": 0, "local_rank": 0, "world_size": 1}


_update = DevicePPO.update


def _reporting_update(self):
    if not getattr(self, "_reported", False):
        self._reported = True
        print(f"[one-rank] backend {dist.get_backend()}, DevicePPO is_multi_gpu={self.is_multi_gpu}, "
              f"graphed update={self.use_cuda_graph}, graphed policy step={self.graph_policy_step}", flush=True)
    return _update(self)


train.CheckpointingRunner._configure_multi_gpu = _one_rank_group
DevicePPO.update = _reporting_update

if __name__ == "__main__":
    train.run_main(train.main)
