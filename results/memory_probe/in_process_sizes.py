"""dexloco.throughput.measure at several sizes in one process, the cycle collector off: does each
size's memory figure read as it does alone (no earlier env or runner still allocated)?

    python results/memory_probe/in_process_sizes.py 16384 8192 4096
"""
import gc, sys, weakref
import torch

import dexloco.throughput as T
import envs.confined as C

refs = []
_init = C.ConfinedEnv.__init__
def _tracked_init(self, *a, **k):
    refs.append(weakref.ref(self)); _init(self, *a, **k)
C.ConfinedEnv.__init__ = _tracked_init

dev = "cuda" if torch.cuda.is_available() else "cpu"
gc.disable()  # as in a large process, where full collections are rare
for n in map(int, sys.argv[1:]):
    row = T.measure("confined_hier", n, dev, 50, 20, 1)
    after = torch.cuda.memory_allocated() / 2**30 if dev == "cuda" else float("nan")
    print(f"SIZE {n}: gpu_mem_gb={row['gpu_mem_gb']} env_steps_per_s={row['env_steps_per_s']:.0f} "
          f"envs alive after: {[r() is not None for r in refs]} torch_alloc_after={after:.3f}", flush=True)
