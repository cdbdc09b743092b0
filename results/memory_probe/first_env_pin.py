"""What keeps the first env of a process alive when it is dropped with the cycle collector off:
the frames holding it, the youngest frames whose chain of callers leads to them, and what holds
those (seen on the CPU: torch.fx.wrap's own frame, from the first import of tensordict inside
make_env; on the GPU: in a process that compiled the kernels).

    WARP_CACHE_PATH=$(mktemp -d) python results/memory_probe/first_env_pin.py NUM_ENVS
"""
import gc, json, sys, types, weakref

gc.disable()
import torch

from dexloco import registry

n = int(sys.argv[1])
dev = "cuda" if torch.cuda.is_available() else "cpu"
env = registry.make_env("confined_hier", n, dev, overrides={"terrain.levels": json.dumps({"hard": 1.0})})
for _ in range(6):
    env.step(torch.zeros(n, 12, device=dev))
ref = weakref.ref(env.unwrapped)
del env
print("PIN alive after del:", ref() is not None, flush=True)


def where(f: types.FrameType) -> str:
    return f"{f.f_code.co_filename.split('site-packages/')[-1]}:{f.f_lineno} {f.f_code.co_name}"


if ref() is not None:
    held_by = gc.get_referrers(ref())
    holders = [r for r in held_by if isinstance(r, types.FrameType)]
    print("PIN referrers of the env:", sorted({type(r).__name__ for r in held_by}))
    print("PIN frames holding the env:", [where(f) for f in holders])

    def leads_to_holder(f):
        while f is not None:
            if any(f is h for h in holders):
                return True
            f = f.f_back
        return False

    frames = [o for o in gc.get_objects() if isinstance(o, types.FrameType) and leads_to_holder(o)]
    callers = {id(f.f_back) for f in frames}
    for f in [f for f in frames if id(f) not in callers][:6]:
        print("PIN youngest frame:", where(f))
        for r in gc.get_referrers(f):
            if r is frames or isinstance(r, list) and any(x is f for x in r[:1]) and r is not f.f_locals:
                continue
            print("PIN    held by", type(r).__name__, repr(r)[:160].replace("\n", " "))
    del held_by, holders, frames, f, r
gc.collect()
print("PIN alive after gc.collect():", ref() is not None)
