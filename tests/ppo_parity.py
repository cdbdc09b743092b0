"""Two PPO algorithms fed the same rollout, for comparing their updates (tests/test_ppo.py).

Without pytest, so that the CUDA half can also run on a GPU host that lacks it:
``python -c "from tests.ppo_parity import cuda_report; print(cuda_report())"``.
"""

from __future__ import annotations

from types import SimpleNamespace

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict

from dexloco.distributed import RankSyncCheck
from dexloco.ppo import DevicePPO

NUM_ENVS, STEPS, ACTIONS = 64, 8, 4
# a learning rate the adaptive KL rule moves within a few minibatches, so the rule itself is compared
ADAPTIVE_KL = {"learning_rate": 3e-3, "desired_kl": 0.002}


def make_ppo(kind: str, device: str = "cpu", **ppo_kwargs) -> PPO:
    """``kind``: "rsl_rl", "eager" or "cuda_graph"; the same seed gives the same networks."""
    torch.manual_seed(0)
    obs = TensorDict({"policy": torch.zeros(NUM_ENVS, 10), "critic": torch.zeros(NUM_ENVS, 13)},
                     batch_size=[NUM_ENVS], device=device)
    groups = {"actor": ["policy"], "critic": ["critic"]}
    actor = MLPModel(obs, groups, "actor", ACTIONS, hidden_dims=(32, 32), obs_normalization=True,
                     distribution_cfg={"class_name": "GaussianDistribution", "init_std": 1.0})
    critic = MLPModel(obs, groups, "critic", 1, hidden_dims=(32, 32), obs_normalization=True)
    storage = RolloutStorage("rl", NUM_ENVS, STEPS, obs, [ACTIONS], device)
    kwargs = dict(num_learning_epochs=3, num_mini_batches=4, device=device, **ppo_kwargs)
    if kind == "rsl_rl":
        return PPO(actor.to(device), critic.to(device), storage, **kwargs)
    return DevicePPO(actor.to(device), critic.to(device), storage, cuda_graph=kind == "cuda_graph", **kwargs)


def rollout(alg: PPO, seed: int) -> None:
    """A reproducible rollout: observations and rewards from ``seed``, actions from the policy."""
    gen = torch.Generator().manual_seed(seed)
    device = alg.device

    def observe() -> TensorDict:
        return TensorDict({"policy": torch.randn(NUM_ENVS, 10, generator=gen),
                           "critic": torch.randn(NUM_ENVS, 13, generator=gen)}, batch_size=[NUM_ENVS]).to(device)

    torch.manual_seed(seed)
    obs = observe()
    with torch.inference_mode():
        for _ in range(STEPS):
            actions = alg.act(obs)
            obs = observe()
            rewards = (actions.sum(-1).cpu() * 0.1 + torch.randn(NUM_ENVS, generator=gen)).to(device)
            dones = (torch.rand(NUM_ENVS, generator=gen) < 0.1).to(device)
            alg.process_env_step(obs, rewards, dones, {"time_outs": torch.zeros_like(dones)})
        alg.compute_returns(obs)


def updated(alg: PPO, iterations: int = 2) -> dict:
    """Rollouts and updates; the parameters, optimiser moments, learning rates and losses after."""
    history = []
    for it in range(iterations):
        rollout(alg, seed=10 + it)
        torch.manual_seed(100 + it)
        losses, stats = alg.update()
        history.append((losses, stats))
    params = {f"actor.{k}": v.detach().cpu().clone() for k, v in alg.actor.state_dict().items()}
    params.update({f"critic.{k}": v.detach().cpu().clone() for k, v in alg.critic.state_dict().items()})
    moments = [s["exp_avg_sq"].detach().cpu().clone() for s in alg.optimizer.state.values()]
    return {"params": params, "moments": moments, "history": history}


def largest_gap(a: dict, b: dict) -> dict[str, float]:
    """The largest differences between two :func:`updated` results."""
    param_gap = max((a["params"][k] - b["params"][k]).abs().max().item() for k in a["params"])
    moment_gap = max((x - y).abs().max().item() for x, y in zip(a["moments"], b["moments"]))
    loss_gap = max(abs(la[k] - lb[k]) / max(abs(la[k]), 1e-8)
                   for (la, _), (lb, _) in zip(a["history"], b["history"]) for k in la)
    lr_gap = max(abs(sa["Optimizer/learning_rate"] - sb["Optimizer/learning_rate"]) / sa["Optimizer/learning_rate"]
                 for (_, sa), (_, sb) in zip(a["history"], b["history"]))
    return {"params": param_gap, "moments": moment_gap, "losses_rel": loss_gap, "lr_rel": lr_gap}


def act_gap() -> dict[str, float]:
    """On CUDA: the graphed policy step against rsl-rl's on the same observations (values, means,
    and the log-probability of the graph's own sampled actions)."""
    ref, graphed = make_ppo("rsl_rl", "cuda"), make_ppo("cuda_graph", "cuda")
    gen = torch.Generator().manual_seed(5)
    gaps = {"values": 0.0, "mean": 0.0, "log_prob": 0.0}
    with torch.inference_mode():
        for _ in range(6):  # three warm-up calls, the capture, then replays
            obs = TensorDict({"policy": torch.randn(NUM_ENVS, 10, generator=gen),
                              "critic": torch.randn(NUM_ENVS, 13, generator=gen)}, batch_size=[NUM_ENVS]).to("cuda")
            actions = graphed.act(obs)
            ref.act(obs)
            a, b = graphed.transition, ref.transition
            log_prob = ref.actor.get_output_log_prob(actions)
            for key, x, y in (("values", a.values, b.values), ("mean", a.distribution_params[0], b.distribution_params[0]),
                              ("log_prob", a.actions_log_prob, log_prob)):
                gaps[key] = max(gaps[key], (x - y).abs().max().item())
    gaps["replayed"] = float(graphed.act_graph_active)
    return gaps


def minibatch_reads_back(alg: DevicePPO) -> bool:
    """On CUDA: whether one op-by-op minibatch of a fresh rollout reads anything back to the host
    (torch's sync debug mode raises at the first such read)."""
    rollout(alg, seed=7)
    alg._data = alg._flat_storage()
    idx = torch.arange(NUM_ENVS * STEPS // 4, device="cuda")
    torch.cuda.set_sync_debug_mode("error")
    try:
        alg._minibatch(idx)
        return False
    except RuntimeError:
        return True
    finally:
        torch.cuda.set_sync_debug_mode("default")


def cuda_report() -> dict:
    """On CUDA: rsl-rl's update against ours op by op and replayed as a graph, with the graph's
    state, and whether the eager update read anything back to the host (torch's sync debug mode)."""
    ref = updated(make_ppo("rsl_rl", "cuda", **ADAPTIVE_KL))
    minibatch_reads_host = minibatch_reads_back(make_ppo("eager", "cuda", **ADAPTIVE_KL))
    eager = updated(make_ppo("eager", "cuda", **ADAPTIVE_KL))
    graph_alg = make_ppo("cuda_graph", "cuda", **ADAPTIVE_KL)
    graphed = updated(graph_alg)
    return {"eager_vs_rsl_rl": largest_gap(ref, eager), "graph_vs_rsl_rl": largest_gap(ref, graphed),
            "graph_active": graph_alg.graph_active, "graph_failed": graph_alg._graph_failed,
            "act_graph_active": graph_alg.act_graph_active, "act_failed": graph_alg._act_failed,
            "act_gap": act_gap(),
            "eager_minibatch_reads_host": minibatch_reads_host,
            "learning_rates": [s["Optimizer/learning_rate"] for _, s in ref["history"]]}


def one_rank_report(device: str) -> dict:
    """The several-GPU update path in a process group of one rank: NCCL on CUDA (all that one GPU
    allows), gloo on CPU. rsl-rl's distributed update against its single-process one (with one
    rank every all-reduce returns its input), ours against rsl-rl's distributed one, whether ours
    kept off the CUDA graphs (no NCCL inside a capture) and, on CUDA, whether a minibatch with its
    all-reduces read anything back to the host."""
    import tempfile

    import torch.distributed as dist

    backend = "nccl" if device == "cuda" else "gloo"
    group = {"global_rank": 0, "local_rank": 0, "world_size": 1}
    single = updated(make_ppo("rsl_rl", device, **ADAPTIVE_KL))
    reads_host = None
    with tempfile.TemporaryDirectory() as tmp:
        dist.init_process_group(backend, init_method=f"file://{tmp}/store", rank=0, world_size=1)
        try:
            theirs = updated(make_ppo("rsl_rl", device, multi_gpu_cfg=group, **ADAPTIVE_KL))
            ours_alg = make_ppo("cuda_graph", device, multi_gpu_cfg=group, **ADAPTIVE_KL)
            ours = updated(ours_alg)
            if device == "cuda":  # the communicator exists by now: its set-up is not a step's work
                reads_host = minibatch_reads_back(ours_alg)
            used = dist.get_backend()
        finally:
            dist.destroy_process_group()
    return {"backend": used, "theirs_vs_single": largest_gap(single, theirs),
            "ours_vs_theirs": largest_gap(theirs, ours), "ours_multi_gpu": ours_alg.is_multi_gpu,
            "ours_graphed": ours_alg.use_cuda_graph or ours_alg.graph_policy_step, "minibatch_reads_host": reads_host}


def allocated_after_dropping(runs: int = 3, collect: bool = False) -> list[int]:
    """On CUDA: torch's allocated bytes after each of ``runs`` graphed algorithms has made its
    rollouts and updates and been dropped, the cycle collector off unless ``collect``. Equal
    figures: a dropped one leaves nothing behind (each used to leave its capture streams' cuBLAS
    workspaces, and its graphs of its own methods kept it in a cycle until a collection)."""
    import gc

    after = []
    gc.collect()
    gc.disable()
    try:
        for _ in range(runs):
            alg = make_ppo("cuda_graph", "cuda")
            updated(alg)
            assert alg.graph_active and alg.act_graph_active
            del alg
            if collect:
                gc.collect()
            torch.cuda.synchronize()
            after.append(torch.cuda.memory_allocated())
    finally:
        gc.enable()
    return after


def two_rank_worker(rank: int, store_path: str, kind: str, out_dir: str) -> None:
    """One of two gloo ranks: its own rollouts (seeds differ by rank), distributed updates, and
    its parameters and learning rates saved for the parent to compare."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{store_path}", rank=rank, world_size=2)
    try:
        torch.set_num_threads(1)
        alg = make_ppo(kind, **ADAPTIVE_KL,
                       multi_gpu_cfg={"global_rank": rank, "local_rank": rank, "world_size": 2})
        alg.broadcast_parameters()
        history = []
        for it in range(2):
            rollout(alg, seed=10 + it + 1000 * rank)
            torch.manual_seed(100 + it + 1000 * rank)
            history.append(alg.update()[1]["Optimizer/learning_rate"])
        params = {k: v.detach().clone() for k, v in alg.actor.state_dict().items()}
        said = []
        check = RankSyncCheck(every=50, last=2, say=lambda line, **_: said.append(line))
        check(SimpleNamespace(alg=alg), 1, {}, {})  # the last iteration: in step
        if rank == 1:
            with torch.no_grad():
                next(alg.critic.parameters()).view(-1)[0] += 1e-3
        check(SimpleNamespace(alg=alg), 1, {}, {})  # rank 1 nudged: out of step by 1e-3
        torch.save({"params": params, "rates": history, "said": said}, f"{out_dir}/{kind}_{rank}.pt")
    finally:
        dist.destroy_process_group()
