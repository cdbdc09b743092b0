"""A dropped env is freed at once: no reference cycle among the env, its managers and its graph.

CPython frees a cycle only when its collector runs, which a few large objects seldom trigger; a
CUDA env's Warp model and data then stayed allocated while the next env was built.
"""

from __future__ import annotations

import gc
import inspect
import subprocess
import sys
import weakref

import pytest
import torch

from dexloco import registry
from dexloco.cuda_graph import GraphedStep, held_slots, tensor_slots
from dexloco.managers import DomainRandomization, GoalCurriculum
from dexloco.weak_refs import WeakHooks, weak_method
from tests.conftest import ROOT


class Owner:
    def __init__(self) -> None:
        self.calls = 0

    def hook(self) -> None:
        self.calls += 1


def test_weak_hooks_keep_order_and_forget_methods_of_freed_objects() -> None:
    a, b, plain = Owner(), Owner(), []
    hooks = WeakHooks()
    hooks.append(a.hook)
    hooks.insert(0, b.hook)
    hooks.append(lambda: plain.append(1))  # a plain function is held as it is
    for hook in hooks:
        hook()
    assert (a.calls, b.calls, plain) == (1, 1, [1])
    assert [h.__self__ for h in hooks if inspect.ismethod(h)] == [b, a]
    del a, hook
    assert len(hooks) == 2 and all(getattr(h, "__self__", b) is b for h in hooks)
    with pytest.raises(TypeError, match="a hook must be callable, got int"):
        hooks.append(3)


def test_weak_method_calls_through_and_refuses_once_freed() -> None:
    owner = Owner()
    call = weak_method(owner.hook)
    call()
    assert owner.calls == 1
    del owner
    with pytest.raises(ReferenceError, match="Owner.hook was called after its object was freed"):
        call()


def test_dropped_env_with_managers_and_graphed_step_is_freed_without_the_cycle_collector() -> None:
    gc.collect()
    gc.disable()  # as in a large process, where full collections are rare
    try:
        env = registry.make_env("confined_hier", 8, "cpu", **{"curriculum.enabled": True})
        base = env.unwrapped
        assert len(base.reset_hooks) == 2 and len(base.step_hooks) == 2  # domain randomisation and curriculum
        # the graphed step as a CUDA env holds it after its capture: the env's state slots kept
        base._graphed = GraphedStep(base, base._step_eager)
        base._graphed._slots = held_slots(tensor_slots([base]))
        owners = {type(ref()) for ref, _, _ in base._graphed._slots}
        assert {DomainRandomization, GoalCurriculum} <= owners  # the managers' state, reached through the hooks
        del owners
        for _ in range(2):  # warm-up steps: eager, through the graphed step's weak reference
            _, _, _, extras = env.step(torch.zeros(8, 12))
        assert base._graphed.calls == 2 and "DomainRand/friction" in extras["log"]
        freed = weakref.ref(base)
        del env, base, extras
        assert freed() is None, "the env was kept alive by a reference cycle"
    finally:
        gc.enable()


def test_graphed_step_check_skips_an_owner_freed_since_the_capture() -> None:
    holder = Owner()
    holder.state = torch.zeros(3)
    slots = {(id(holder), "state"): (holder, "state", holder.state)}
    held = held_slots(slots)
    step = GraphedStep(holder, holder.hook)
    step._slots = held
    step.check()
    holder.state = torch.ones(3)
    with pytest.raises(RuntimeError, match="Owner.state was replaced between graph replays"):
        step.check()
    kept = held[0][2]
    del holder, slots
    step.check()  # nothing to compare against: the graph still holds the tensor itself
    assert torch.equal(kept, torch.zeros(3))
    with pytest.raises(ReferenceError, match="the env of this graphed step was freed"):
        step.env


def test_first_env_of_a_process_is_freed_without_the_cycle_collector() -> None:
    """The first import of tensordict leaves a cycle through the frames that import it; made from
    inside make_env, it held the first env of a process until a full collection."""
    script = ("import gc, weakref\n"
              "gc.disable()\n"
              "from dexloco import registry\n"
              "env = registry.make_env('confined_hier', 2, 'cpu')\n"
              "freed = weakref.ref(env.unwrapped)\n"
              "del env\n"
              "print('freed' if freed() is None else 'alive')\n")
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-1] == "freed"


def test_make_env_collects_the_garbage_cycles_its_build_leaves(monkeypatch) -> None:
    """Warp's code generator, compiling a first build's kernels, keeps the tracebacks of errors it
    handles in garbage cycles that hold the frames it ran under, the env's __init__ among them; a
    stand-in here, on the CPU without compiling."""
    from envs.confined import ConfinedEnv

    init = ConfinedEnv.__init__

    def init_leaving_a_traceback_cycle(self, *args, **kwargs):
        init(self, *args, **kwargs)
        try:
            raise KeyError("a symbol the code generator looked up")
        except KeyError as err:
            kept = err  # noqa: F841 - this frame -> the error -> its traceback -> this frame, which holds self

    monkeypatch.setattr(ConfinedEnv, "__init__", init_leaving_a_traceback_cycle)
    gc.collect()
    gc.disable()
    try:
        env = registry.make_env("confined_hier", 2, "cpu")
        freed = weakref.ref(env.unwrapped)
        del env
        assert freed() is None, "make_env left a cycle holding the env"
    finally:
        gc.enable()
