"""The whole env step replayed as one CUDA graph.

Besides the physics (already a Warp graph) one step of the confined task launches some 850
small torch kernels — observations, rewards, planner, resets — whose launch cost on an H100
(≈ 11 ms a step, whatever the number of envs) exceeded the physics at 4096 envs. Captured once
and replayed, they cost a few microseconds each.

A CUDA graph replays fixed memory: it reads the tensors the code read during capture and writes
into tensors of the graph's own pool. The env's code rebinds state (``self.x = torch.where(...)``)
rather than writing in place, so after the captured body every state tensor that was rebound is
copied back, inside the graph, into the tensor it replaced, and the attribute points at that
tensor again. Each replay then reads and writes the same memory, and code outside the step
(benchmark, play, the managers, tests) reads current values from the usual attributes.

State is found by walking the env: attributes of objects of this project's packages, dict
values, and the objects behind bound-method hooks (the managers). Between replays the slots
must keep their tensors — write in place (``t[:] = ...``), not rebind: :meth:`GraphedStep.check`
names the offender.
"""

from __future__ import annotations

import inspect
import sys
import weakref
from collections.abc import Callable, Iterable

import torch

from dexloco.weak_refs import weak_method

_OWN_PACKAGES = ("envs.", "dexloco.", "planners.", "rewards.")

# (container id, key) -> (container, key, tensor); a container is an object (attribute) or a dict (item)
Slots = dict[tuple[int, object], tuple[object, object, torch.Tensor]]


def tensor_slots(roots: Iterable[object]) -> Slots:
    """Every tensor held by an attribute or dict entry reachable from ``roots``."""
    found: Slots = {}
    seen: set[int] = set()
    stack = list(roots)
    while stack:
        obj = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if inspect.ismethod(obj):
            stack.append(obj.__self__)
            continue
        if isinstance(obj, weakref.ref):  # a weakly held hook (dexloco.weak_refs.WeakHooks)
            target = obj()
            if target is not None:
                stack.append(target)
            continue
        if isinstance(obj, (list, tuple)):
            stack.extend(obj)
            continue
        if isinstance(obj, dict):
            items = list(obj.items())
        elif type(obj).__module__.startswith(_OWN_PACKAGES) and hasattr(obj, "__dict__"):
            items = list(vars(obj).items())
        else:
            continue
        for key, value in items:
            if isinstance(value, torch.Tensor):
                found[(id(obj), key)] = (obj, key, value)
            else:
                stack.append(value)
    return found


def _slot_name(owner: object, key: object) -> str:
    return f"{type(owner).__name__}[{key!r}]" if isinstance(owner, dict) else f"{type(owner).__name__}.{key}"


def _put(owner: object, key: object, value: torch.Tensor) -> None:
    if isinstance(owner, dict):
        owner[key] = value
    else:
        object.__setattr__(owner, key, value)


def _same_view(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.data_ptr() == b.data_ptr() and a.shape == b.shape and a.stride() == b.stride() and a.dtype == b.dtype


def write_back(before: Slots, roots: Iterable[object]) -> int:
    """Copy every rebound state tensor into the tensor it replaced and point the slot at it again.

    Values are read before any is written, so ``a = b; b = new`` keeps ``a`` as the old ``b``.
    Returns the number of copies. Raises where a rebound slot changed shape or dtype, or shares
    memory with state that was not rebound (copying there would overwrite that state).
    """
    after = tensor_slots(roots)
    rebound = []  # (owner, key, old, new, whether new is other memory than old)
    for slot, (owner, key, old) in before.items():
        cur = after.get(slot)
        if cur is None or cur[2] is old:
            continue
        new = cur[2]
        if new.shape != old.shape or new.dtype != old.dtype:
            raise RuntimeError(f"{_slot_name(owner, key)} changed from {tuple(old.shape)} {old.dtype} to "
                               f"{tuple(new.shape)} {new.dtype} in the step: it cannot be replayed as a graph")
        rebound.append((owner, key, old, new, not _same_view(old, new)))
    moved = {(id(o), k) for o, k, _, _, other in rebound if other}
    live = {old.untyped_storage().data_ptr() for slot, (_, _, old) in before.items() if slot not in moved}
    targets = {old.untyped_storage().data_ptr() for _, _, old, _, _ in rebound}
    copies = []
    for owner, key, old, new, other in rebound:
        if other:
            if old.untyped_storage().data_ptr() in live:
                raise RuntimeError(f"{_slot_name(owner, key)} shares memory with other state (a view into it) and "
                                   "was rebound in the step; write it in place so that a graph can replay it")
            # a value that is itself a slot's old tensor is read now, before that slot is overwritten
            source = new.clone() if new.untyped_storage().data_ptr() in targets else new
            copies.append((old, source))
        _put(owner, key, old)
    for old, source in copies:
        old.copy_(source)
    return len(copies)


# (owner, key, tensor) as the graph keeps it: the tensor strongly (the graph replays into its
# memory), the owner through a callable that returns it or None once it is gone
HeldSlot = tuple[Callable[[], object], object, torch.Tensor]


def held_slots(slots: Slots) -> list[HeldSlot]:
    """``slots`` with each object owner held weakly: owners are the env and its managers, which
    hold the env, so strong references from the env's own graph would make a cycle. Dict owners
    are plain containers of state and are held as they are."""
    held = []
    for owner, key, tensor in slots.values():
        ref = (lambda d=owner: d) if isinstance(owner, dict) else weakref.ref(owner)
        held.append((ref, key, tensor))
    return held


def capturing(graph: "torch.cuda.CUDAGraph", device: torch.device):
    """Capture into ``graph`` on the current stream (the one torch and Warp share, see
    :class:`dexloco.sim.BatchedSim`), in the thread-local mode Warp's external capture assumes."""
    return torch.cuda.graph(graph, stream=torch.cuda.current_stream(device), capture_error_mode="thread_local")


class GraphedStep:
    """``env.step`` run eagerly ``warmup`` times, then captured once and replayed.

    Args:
        env: the innermost :class:`~envs.confined.ConfinedEnv` (on CUDA, Warp backend).
        eager_step: the env's plain step function.
        warmup: eager steps before the capture (lazy state and kernel modules settle).

    The graph's outputs are copied per step: rsl-rl keeps the observation of one step while it
    takes the next. If the capture fails (an op that cannot be captured), the env is put back as it
    was and steps eagerly from then on, with one line on stderr saying why.
    """

    def __init__(self, env, eager_step: Callable, warmup: int = 3) -> None:
        # the env holds this step: references back to it are weak, or neither would be freed
        # before a run of the cycle collector (dexloco.weak_refs)
        self._env = weakref.ref(env)
        self.eager_step = weak_method(eager_step) if inspect.ismethod(eager_step) else eager_step
        self.warmup = warmup
        self.calls = 0
        self.graph: torch.cuda.CUDAGraph | None = None
        self.failed: str | None = None
        self._slots: list[HeldSlot] = []

    @property
    def env(self):
        env = self._env()
        if env is None:
            raise ReferenceError("the env of this graphed step was freed")
        return env

    def __call__(self, actions: torch.Tensor):
        self.calls += 1
        if self.graph is None:
            if self.failed is not None or self.calls <= self.warmup:
                return self.eager_step(actions)
            if not self._capture(actions):
                return self.eager_step(actions)
        self.check()
        self._actions.copy_(actions)
        self.graph.replay()
        self.env.common_step_counter += 1
        return self._outputs()

    def _capture(self, actions: torch.Tensor) -> bool:
        env = self.env
        self._actions = actions.detach().to(env.device).clone()
        before = tensor_slots([env])  # the env's hook lists lead to the managers' state
        counter, obs_before, generator = env.common_step_counter, env._obs, env.generator
        try:
            graph = torch.cuda.CUDAGraph()
            if hasattr(graph, "register_generator_state"):
                graph.register_generator_state(env.generator)
            else:  # an older torch captures only its default generator: draw from it, seeded from ours
                default = torch.cuda.default_generators[env.device.index]
                default.manual_seed(int(torch.randint(2**62, (1,), generator=generator, device=env.device)))
                env.generator = default
            with capturing(graph, env.device):
                obs, rewards, dones, extras = self.eager_step(self._actions)
                names = list(extras["log"])
                log = torch.stack([extras["log"][k].float() for k in names])
                time_outs = extras["time_outs"]
                write_back(before, [env])
        except Exception as err:  # noqa: BLE001 - any capture failure falls back to eager stepping
            for owner, key, old in before.values():
                _put(owner, key, old)
            env.common_step_counter, env._obs, env.generator = counter, obs_before, generator
            self.failed = f"{type(err).__name__}: {err}".splitlines()[0]
            print(f"[dexloco] the env step could not be captured as a CUDA graph ({self.failed}); stepping eagerly",
                  file=sys.stderr, flush=True)
            return False
        env.common_step_counter = counter  # the capture only recorded the step; the replay runs it
        self.graph = graph
        self._static = (obs, rewards, dones, time_outs, log, names)
        self._slots = held_slots(before)
        return True

    @property
    def active(self) -> bool:
        """Whether steps replay the captured graph."""
        return self.graph is not None

    def _outputs(self):
        obs, rewards, dones, time_outs, log, names = self._static
        fresh = obs.clone()
        self.env._obs = fresh
        extras = {"time_outs": time_outs.clone(), "log": dict(zip(names, log.clone().unbind(0)))}
        return fresh, rewards.clone(), dones.clone(), extras

    def check(self) -> None:
        """Raise if a state slot was rebound since the capture (the graph would not see it)."""
        for ref, key, tensor in self._slots:
            owner = ref()
            if owner is None:  # a manager dropped since the capture; the graph keeps its tensors
                continue
            held = owner[key] if isinstance(owner, dict) else getattr(owner, key)
            if held is not tensor:
                raise RuntimeError(f"{_slot_name(owner, key)} was replaced between graph replays of the env step; "
                                   "write into it in place (t[:] = ...)")
