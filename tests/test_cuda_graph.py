"""The state write-back that lets the env step replay as a CUDA graph (dexloco.cuda_graph).

The graph itself needs a GPU; what makes it correct — every rebound state tensor copied back
into the memory the next replay reads — runs the same on CPU and is checked here against plain
stepping.
"""

from __future__ import annotations

import traceback

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from dexloco import registry
from dexloco.cuda_graph import GraphedStep, tensor_slots, write_back
from tests.conftest import ROOT


class Holder:  # a stand-in for env state; its module is this project's
    pass


Holder.__module__ = "dexloco.tests_holder"


def test_write_back_reads_every_value_before_writing():
    h = Holder()
    h.a, h.b, h.log = torch.tensor([1.0]), torch.tensor([2.0]), {"x": torch.tensor([5.0])}
    a0, b0, x0 = h.a, h.b, h.log["x"]
    before = tensor_slots([h])
    h.a = h.b  # a takes the old b ...
    h.b = h.b + 10.0  # ... while b moves on
    h.log["x"] = h.log["x"] * 2
    assert write_back(before, [h]) == 3
    assert h.a is a0 and h.b is b0 and h.log["x"] is x0
    assert (a0.item(), b0.item(), x0.item()) == (2.0, 12.0, 10.0)


def test_write_back_refuses_a_rebound_view_of_live_state():
    h = Holder()
    h.state = torch.zeros(4, 3)
    h.part = h.state[:, 0]
    before = tensor_slots([h])
    h.part = torch.ones(4)
    with pytest.raises(RuntimeError, match="Holder.part shares memory"):
        write_back(before, [h])
    h.part = h.state[:, 0]  # the same view again is no rebinding at all
    h.shape = torch.zeros(2)
    before = tensor_slots([h])
    h.shape = torch.zeros(3)
    with pytest.raises(RuntimeError, match="Holder.shape changed"):
        write_back(before, [h])


# short episodes: time-outs reset envs inside the compared steps
WARP = {"sim.backend": "warp", "curriculum.enabled": True, "termination.episode_length_s": 0.3}


def _rollout(step, env, actions):
    out = []
    for a in actions:
        obs, rew, done, extras = step(a)
        out.append(torch.cat([obs["policy"], obs["critic"], rew[:, None], done[:, None].float(),
                              extras["time_outs"][:, None].float()], 1))
    base = env.unwrapped
    state = torch.cat([base.trunk_pos, base.command_manager.local_pose, base.command_manager.goal_xy,
                       base.feet_air_time, base.last_actions, base.episode_length_buf[:, None].float()], 1)
    return torch.stack(out), state, extras["log"]


def test_stepping_with_write_back_equals_plain_stepping():
    """Each step's rebound state copied back in place (what a replay does) changes nothing."""
    gen = torch.Generator().manual_seed(1)
    actions = [1.5 * torch.randn(8, 12, generator=gen) for _ in range(40)]  # strong enough to topple some
    plain = registry.make_env("confined_hier", 8, "cpu", seed=5, **WARP)
    written = registry.make_env("confined_hier", 8, "cpu", seed=5, **WARP)
    base = written.unwrapped
    assert base._graphed is None and base.cfg.sim.cuda_graph  # on CPU the env steps eagerly
    copies = []

    def step_with_write_back(a):
        before = tensor_slots([base])
        result = base._step_eager(a)
        copies.append(write_back(before, [base]))
        after = tensor_slots([base])
        assert all(after[slot][2] is t for slot, (_, _, t) in before.items())
        return result

    plain.step(actions[0])  # the first step sets up lazy state (as the graph's warm-up steps do)
    written.step(actions[0])
    ref, ref_state, ref_log = _rollout(plain.step, plain, actions[1:])
    got, got_state, got_log = _rollout(step_with_write_back, written, actions[1:])
    assert min(copies) > 20  # the env really does rebind its state, and all of it came back
    assert torch.equal(ref, got) and torch.equal(ref_state, got_state)
    assert plain.unwrapped.episode_stats.names == base.episode_stats.names
    assert all(torch.equal(ref_log[k], got_log[k]) for k in ref_log)
    assert (ref[..., -2] > 0).any()  # resets happened inside the compared steps


def test_failed_capture_puts_the_env_back_and_steps_eagerly(capsys):
    """Without CUDA the capture fails at once: the env must come out as it went in."""
    gen = torch.Generator().manual_seed(2)
    actions = [torch.randn(8, 12, generator=gen) for _ in range(6)]
    plain = registry.make_env("confined_hier", 8, "cpu", seed=7, **WARP)
    graphed = registry.make_env("confined_hier", 8, "cpu", seed=7, **WARP)
    base = graphed.unwrapped
    step = GraphedStep(base, base._step_eager, warmup=2)
    ref, ref_state, _ = _rollout(plain.step, plain, actions)
    got, got_state, _ = _rollout(step, graphed, actions)
    assert step.graph is None and step.failed
    assert "stepping eagerly" in capsys.readouterr().err
    assert torch.equal(ref, got) and torch.equal(ref_state, got_state)
    assert base.common_step_counter == plain.unwrapped.common_step_counter == 6


class _HostTraffic(TorchDispatchMode):
    """Records ops that, on CUDA, copy host data to the device or read a value back to the host."""

    HOST_OPS = {"lift_fresh", "lift_fresh_copy", "_local_scalar_dense", "nonzero", "masked_select", "unique_dim",
                "_unique2"}

    def __init__(self) -> None:
        super().__init__()
        self.hits: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func.__name__.split(".")[0]
        moves = name == "_to_copy" and kwargs.get("device") is not None
        if name in self.HOST_OPS or moves:
            stack = traceback.extract_stack()
            # a zero-copy torch view of a Warp array (wp.to_torch) is not a copy
            if not any("/warp/" in f.filename for f in stack):
                own = [f for f in stack if f.filename.startswith(str(ROOT)) and "/tests/" not in f.filename]
                self.hits.append(f"{name} at " + (f"{own[-1].filename}:{own[-1].lineno}" if own else "?"))
        return func(*args, **kwargs)


@pytest.mark.parametrize("task", ["confined_hier", "confined_e2e", "confined_param"])
def test_env_step_has_no_host_traffic(task):
    """What a CUDA graph capture refuses (and eager steps pay a sync for): no tensor built from
    host data, moved between devices or read back, in steps with resets and every manager on."""
    env = registry.make_env(task, 8, "cpu", seed=3, **{**WARP, "termination.episode_length_s": 0.1})
    gen = torch.Generator().manual_seed(2)
    actions = [torch.randn(8, 12, generator=gen) for _ in range(9)]
    for a in actions[:3]:
        env.step(a)
    spy = _HostTraffic()
    with spy:
        for a in actions[3:]:  # episodes of 5 steps: every env resets in here
            env.step(a)
    assert env.unwrapped.episode_length_buf.max() < 5
    assert not spy.hits, "host traffic in the env step: " + "; ".join(sorted(set(spy.hits)))
