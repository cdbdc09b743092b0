"""Which GPU allocations stay after an env (and its runner) go out of scope: one variant a process.

    python results/memory_probe/memprobe.py VARIANT NUM_ENVS   # run_variants.sh runs four of them

Variants: env (the task on hard terrain, 6 steps), env_runner (and rsl-rl's OnPolicyRunner, 2
iterations), nograph (the env step not graphed), eagerppo (the update not graphed), measure
(dexloco.throughput.measure), ..._twice (the same again in the process), gc_effect (readings
before and after a gc.collect(), the collector otherwise off; gc_effect_env without the runner).
Each reading runs the cycle collector first unless it says otherwise; the report lists what is
still alive: envs (weak references), Warp arrays, graphs, streams, CUDA tensors, and torch's
allocator snapshot by the frames that allocated each live block. Output of the sixty-fifth
session on an H100: h100_4096_envs.log (docs/performance.md).
"""
import collections, gc, json, sys, weakref
import torch

variant, n = sys.argv[1], int(sys.argv[2])
dev = "cuda" if torch.cuda.is_available() else "cpu"
if dev == "cuda":
    torch.cuda.memory._record_memory_history(max_entries=500000)
import warp as wp
wp.init()
from rsl_rl.runners import OnPolicyRunner
from dexloco import registry
import dexloco.throughput as T

def mem(tag, collect=True):
    if collect:
        gc.collect()
    if dev != "cuda":
        print(f"MEM {variant} {tag}: cpu"); return {}
    torch.cuda.synchronize()
    m = {"warp_used": wp.get_mempool_used_mem_current("cuda:0") / 2**30,
         "torch_alloc": torch.cuda.memory_allocated() / 2**30, "torch_reserved": torch.cuda.memory_reserved() / 2**30,
         "free_dev": torch.cuda.mem_get_info()[0] / 2**30}
    print(f"MEM {variant} {tag}: " + " ".join(f"{k}={v:.3f}" for k, v in m.items()), flush=True)
    return m

refs = []
import envs.confined as C
_init = C.ConfinedEnv.__init__
def _tracked_init(self, *a, **k):
    refs.append(weakref.ref(self)); _init(self, *a, **k)
C.ConfinedEnv.__init__ = _tracked_init
def run_once():
    over = {"terrain.levels": json.dumps({"hard": 1.0})}
    if "nograph" in variant:
        over["sim.cuda_graph"] = "false"
    if variant.startswith("measure"):
        T.measure("confined_hier", n, dev, 50, 20, 1)
        return
    env = registry.make_env("confined_hier", n, dev, overrides=over)
    for _ in range(6):
        env.step(torch.zeros(n, 12, device=dev))
    if "runner" in variant or variant == "gc_effect":
        ppo = "eager" if "eagerppo" in variant else "cuda_graph"
        runner = OnPolicyRunner(env, registry.make_train_cfg("confined_hier", {"ppo_update": ppo}), log_dir=None, device=dev)
        runner.learn(2)
        refs.append(weakref.ref(runner))

def live_report():
    alive = [r() is not None for r in refs]
    print(f"ALIVE {variant}: {alive}")
    for r in refs:
        obj = r()
        if obj is not None:
            for ref in gc.get_referrers(obj):
                if ref is refs: continue
                print("  referrer:", type(ref).__name__, repr(ref)[:160])
    arrs = [o for o in gc.get_objects() if isinstance(o, wp.array) and str(getattr(o, "device", "")).startswith("cuda")]
    byshape = collections.Counter((str(a.dtype.__name__ if hasattr(a.dtype, '__name__') else a.dtype), a.shape) for a in arrs)
    print(f"WARP_ARRAYS {variant}: {len(arrs)} live, {sum(a.capacity for a in arrs)/2**30:.3f} GB; top {byshape.most_common(8)}")
    for a in sorted(arrs, key=lambda a: -a.capacity)[:5]:
        rs = [type(x).__name__ + ":" + (",".join(list(x.keys())[:6]) if isinstance(x, dict) else repr(x)[:80]) for x in gc.get_referrers(a)][:4]
        print(f"  warp array {a.shape} {a.capacity/2**20:.1f} MB referrers {rs}")
    graphs = [o for o in gc.get_objects() if isinstance(o, (wp.Graph, torch.cuda.CUDAGraph))]
    print(f"GRAPHS {variant}: {collections.Counter(type(g).__name__ for g in graphs)}")
    streams = [o for o in gc.get_objects() if isinstance(o, (torch.cuda.Stream, wp.Stream))]
    print(f"STREAMS {variant}: {collections.Counter(type(g).__name__ for g in streams)}")
    ts = [o for o in gc.get_objects() if isinstance(o, torch.Tensor) and o.is_cuda]
    print(f"TORCH_TENSORS {variant}: {len(ts)} live via gc, {sum(t.untyped_storage().nbytes() for t in ts)/2**30:.3f} GB")
    if dev == "cuda":
        snap = torch.cuda.memory._snapshot()
        agg = collections.Counter(); pools = collections.Counter()
        for seg in snap["segments"]:
            for b in seg["blocks"]:
                if b["state"] != "active_allocated": continue
                frames = [f for f in b.get("frames", []) if "/site-packages/torch/" not in f["filename"]]
                key = " < ".join(f"{f['filename'].split('/')[-1]}:{f['line']}:{f['name']}" for f in frames[:4])
                agg[key] += b["size"]; pools[str(seg.get("segment_pool_id"))] += b["size"]
        print(f"SNAP {variant}: active {sum(agg.values())/2**30:.3f} GB; by pool {[(k, round(v/2**30,3)) for k,v in pools.most_common(6)]}")
        for key, size in agg.most_common(12):
            print(f"  {size/2**20:8.1f} MB  {key}")

def clear():
    if dev == "cuda":
        fn = getattr(torch._C, "_cuda_clearCublasWorkspaces", None)
        if fn is None:
            print("no _cuda_clearCublasWorkspaces")
        else:
            fn(); mem("after clearing cuBLAS workspaces")
        torch.cuda.empty_cache(); mem("after empty_cache")

mem("start")
if variant.startswith("gc_effect"):
    gc.disable()  # as in a large process, where full collections are rare
    for k in (1, 2):
        run_once()
        print(f"ALIVE {variant} run {k}, before gc: {[r() is not None for r in refs]}")
        mem(f"run {k}, before gc", collect=False); mem(f"run {k}, after gc")
    clear()
    sys.exit(0)
run_once(); mem("after 1st")
live_report()
if variant.endswith("twice"):
    run_once(); mem("after 2nd"); live_report()
clear()
