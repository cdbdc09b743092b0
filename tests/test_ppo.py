"""dexloco.ppo.DevicePPO against rsl-rl's PPO: the same update, and checkpoints both can load."""

from __future__ import annotations

import copy

import pytest
import torch
from rsl_rl.algorithms import PPO
from tensordict import TensorDict
from torch.utils._python_dispatch import TorchDispatchMode

from cfg.base import TrainCfg
from dexloco.config import ConfigError, apply_overrides
from dexloco.ppo import DevicePPO
from tests.ppo_parity import ADAPTIVE_KL, cuda_report, largest_gap, make_ppo, rollout, updated

VARIANTS = {
    "adaptive": ADAPTIVE_KL,
    "fixed, plain value loss, per-minibatch advantages": dict(
        schedule="fixed", use_clipped_value_loss=False, normalize_advantage_per_mini_batch=True),
}


def assert_same_update(gap: dict[str, float]) -> None:
    """Our update op by op against rsl-rl's on one CPU: the same to float rounding."""
    assert gap["params"] < 1e-5 and gap["moments"] < 1e-7, gap
    assert gap["losses_rel"] < 1e-4 and gap["lr_rel"] < 1e-6, gap


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_eager_update_matches_rsl_rl(variant: str) -> None:
    kwargs = VARIANTS[variant]
    ref = updated(make_ppo("rsl_rl", **kwargs))
    ours = updated(make_ppo("eager", **kwargs))
    assert_same_update(largest_gap(ref, ours))
    moved = max((ref["params"][k] - make_ppo("rsl_rl", **kwargs).actor.state_dict()[k.removeprefix("actor.")]).abs().max()
                for k in ref["params"] if k.startswith("actor.mlp"))
    assert moved > 1e-3  # the update did train
    rates = [s["Optimizer/learning_rate"] for _, s in ref["history"]]
    if kwargs.get("schedule", "adaptive") == "adaptive":
        # the KL rule acted, so its device form is compared
        assert rates[-1] != pytest.approx(ADAPTIVE_KL["learning_rate"])
    else:
        assert rates == [1e-3, 1e-3]


def test_checkpoints_load_both_ways() -> None:
    ours = make_ppo("eager")
    rollout(ours, seed=1)
    ours.update()
    saved = ours.save()
    groups = saved["optimizer_state_dict"]["param_groups"]
    assert all(isinstance(g["lr"], float) and not g["capturable"] for g in groups)

    theirs = make_ppo("rsl_rl")
    theirs.load(saved, None, True)
    assert theirs.learning_rate == pytest.approx(ours.learning_rate)
    rollout(theirs, seed=2)
    theirs.update()  # rsl-rl's own update runs on the state we wrote

    again = make_ppo("eager")
    again.load(theirs.save(), None, True)
    assert again.optimizer.param_groups[0]["lr"] is again._lr
    assert float(again._lr) == pytest.approx(theirs.learning_rate)
    rollout(again, seed=3)
    again.update()
    steps = {float(state["step"]) for state in again.optimizer.state.values()}
    assert steps == {3 * 12.0}  # three updates of 3 epochs x 4 minibatches: the count carried over


def test_resumed_from_rsl_rl_s_checkpoint_the_update_still_matches() -> None:
    """A run trained with rsl-rl's update and resumed with ours (the default since the
    thirty-seventh session) goes on as rsl-rl's would: the learning rate the KL rule had reached
    and Adam's moments carry over. Each loads its own copy, as torch.load gives it."""
    trained = make_ppo("rsl_rl", **ADAPTIVE_KL)
    rollout(trained, seed=1)
    trained.update()
    saved = trained.save()
    assert saved["optimizer_state_dict"]["param_groups"][0]["lr"] != pytest.approx(ADAPTIVE_KL["learning_rate"])
    ref, ours = make_ppo("rsl_rl", **ADAPTIVE_KL), make_ppo("eager", **ADAPTIVE_KL)
    ref.load(copy.deepcopy(saved), None, True)
    ours.load(copy.deepcopy(saved), None, True)
    assert_same_update(largest_gap(updated(ref, iterations=3), updated(ours, iterations=3)))


def test_unsupported_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="capturable optimiser"):
        make_ppo("eager", optimizer="sgd")
    with pytest.raises(ConfigError, match="ppo_update"):
        apply_overrides(TrainCfg(), {"ppo_update": "graph"})


def test_train_config_selects_the_update() -> None:
    graphed = TrainCfg().to_rsl_rl()["algorithm"]
    assert graphed["class_name"] == "dexloco.ppo:DevicePPO" and graphed["cuda_graph"] is True
    eager = apply_overrides(TrainCfg(), {"ppo_update": "eager"}).to_rsl_rl()["algorithm"]
    assert eager["class_name"] == "dexloco.ppo:DevicePPO" and eager["cuda_graph"] is False
    plain = apply_overrides(TrainCfg(), {"ppo_update": "rsl_rl"}).to_rsl_rl()["algorithm"]
    assert plain["class_name"] == "PPO" and "cuda_graph" not in plain


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graph_update_matches_rsl_rl() -> None:
    report = cuda_report()
    assert report["graph_active"] and report["graph_failed"] is None, report
    assert not report["eager_minibatch_reads_host"], report
    assert report["act_graph_active"] and report["act_failed"] is None, report
    assert report["act_gap"]["replayed"] and max(report["act_gap"][k] for k in ("values", "mean", "log_prob")) < 1e-4
    for gaps in (report["eager_vs_rsl_rl"], report["graph_vs_rsl_rl"]):
        assert gaps["params"] < 1e-4 and gaps["lr_rel"] < 1e-5, report


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_dropped_graphed_updates_leave_no_allocations() -> None:
    from tests.ppo_parity import allocated_after_dropping

    first, *later = allocated_after_dropping()
    assert later == [first] * len(later), (first, later)


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_a_one_rank_group_runs_the_several_gpu_update(device: str) -> None:
    """With one GPU, NCCL can still carry every all-reduce of the several-GPU update."""
    from tests.ppo_parity import one_rank_report

    report = one_rank_report(device)
    assert report["backend"] == ("nccl" if device == "cuda" else "gloo"), report
    assert report["ours_multi_gpu"] and not report["ours_graphed"], report
    assert report["minibatch_reads_host"] is (False if device == "cuda" else None), report
    assert report["theirs_vs_single"]["params"] < 1e-6 and report["theirs_vs_single"]["lr_rel"] < 1e-5, report
    assert report["ours_vs_theirs"]["params"] < 1e-4 and report["ours_vs_theirs"]["lr_rel"] < 1e-5, report


def test_device_ppo_is_a_ppo() -> None:
    assert issubclass(DevicePPO, PPO)


def test_two_ranks_stay_in_step_and_match_rsl_rl(tmp_path) -> None:
    """The several-GPU path on gloo: the KL all-reduced on the device gives every rank the same
    learning rate, so the ranks' networks stay equal, and equal to rsl-rl's distributed update's;
    train.py's rank check finds them in step, and out of step once one rank's critic is nudged."""
    import torch.multiprocessing as mp

    from tests.ppo_parity import two_rank_worker

    for kind in ("rsl_rl", "eager"):
        mp.spawn(two_rank_worker, args=(str(tmp_path / f"store_{kind}"), kind, str(tmp_path)), nprocs=2)
    got = {(kind, r): torch.load(tmp_path / f"{kind}_{r}.pt") for kind in ("rsl_rl", "eager") for r in (0, 1)}
    ours0, ours1, theirs0 = got["eager", 0], got["eager", 1], got["rsl_rl", 0]
    assert ours0["rates"] == ours1["rates"] and ours0["rates"] == pytest.approx(theirs0["rates"], rel=1e-5)
    for name, value in ours0["params"].items():
        assert torch.equal(value, ours1["params"][name]), name
        assert torch.allclose(value, theirs0["params"][name], atol=1e-5), name
    for kind in ("rsl_rl", "eager"):  # train.py's check between iterations sees both states
        in_step, nudged = got[kind, 0]["said"]
        assert in_step == "[train] ranks in step at iteration 2", in_step
        assert "ranks out of step at iteration 2: networks differ by up to 0.001;" in nudged, nudged


class _FailingGraph:
    """Stands in for rsl-rl's CudaGraphCallable: ``num_calls`` eager calls made, each call raising."""

    def __init__(self, num_calls: int) -> None:
        self.graph, self.num_calls, self.num_warmup = None, num_calls, 3

    def __call__(self, arg):
        raise RuntimeError("operation not permitted when stream is capturing\nmore")


class _FailingCapture(_FailingGraph):
    """As torch's capture fails: the op's error, then ending the capture raises another."""

    def __call__(self, arg):
        try:
            super().__call__(arg)
        except RuntimeError:
            raise RuntimeError("operation failed due to a previous error during capture")


def test_a_failed_capture_falls_back_and_other_failures_raise(capsys) -> None:
    from dexloco.ppo import _replay

    out, reason = _replay(_FailingGraph(num_calls=3), None, "the PPO minibatch")
    assert out is None and reason == "RuntimeError: operation not permitted when stream is capturing"
    assert "the PPO minibatch could not be captured as a CUDA graph" in capsys.readouterr().err
    with pytest.raises(RuntimeError):  # an eager warm-up call's error is the update's own
        _replay(_FailingGraph(num_calls=1), None, "the PPO minibatch")
    _, reason = _replay(_FailingCapture(num_calls=3), None, "the policy step")
    assert reason == ("RuntimeError: operation failed due to a previous error during capture "
                      "(first: RuntimeError: operation not permitted when stream is capturing)")


class _HostReads(TorchDispatchMode):
    """Records the ops that read a value back to the host, which no CUDA graph can hold: ``.item()``
    and ops whose kernels do it themselves (``torch.normal`` checks a tensor std, ``nonzero``...)."""

    READS = {torch.ops.aten._local_scalar_dense.default, torch.ops.aten.nonzero.default,
             torch.ops.aten.normal.Tensor_Tensor, torch.ops.aten.normal.float_Tensor,
             torch.ops.aten.masked_select.default, torch.ops.aten.unique_consecutive.default,
             torch.ops.aten._unique2.default}

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in self.READS:
            self.seen.append(str(func))
        return func(*args, **(kwargs or {}))


def test_the_graphed_steps_read_nothing_back_to_the_host(monkeypatch) -> None:
    alg = make_ppo("eager", **ADAPTIVE_KL)
    rollout(alg, seed=7)
    # Adam's step is left out: on CUDA it runs capturable and reads nothing, on a CPU it reads its
    # step counts
    monkeypatch.setattr(alg.optimizer, "step", lambda: None)
    alg._data = alg._flat_storage()
    obs = alg._data["observations"][:16]
    with _HostReads() as reads:
        alg._minibatch(torch.arange(16))
        alg._policy_step(obs)
    assert reads.seen == []
    with _HostReads() as reads:  # the check sees what rsl-rl's own forward pass does
        alg.actor(obs, stochastic_output=True)
    assert reads.seen == ["aten.normal.Tensor_Tensor"]


def test_the_graphed_policy_step_draws_rsl_rl_s_actions() -> None:
    ours, theirs = make_ppo("eager"), make_ppo("rsl_rl")
    obs = TensorDict({"policy": torch.randn(64, 10), "critic": torch.randn(64, 13)}, batch_size=[64])
    torch.manual_seed(3)
    with torch.inference_mode():
        theirs.act(obs)
    torch.manual_seed(3)
    out = ours._policy_step(obs)
    t = theirs.transition
    for key, expected in (("actions", t.actions), ("values", t.values), ("log_prob", t.actions_log_prob),
                          ("mean", t.distribution_params[0]), ("std", t.distribution_params[1])):
        assert torch.equal(out[key], expected), key
