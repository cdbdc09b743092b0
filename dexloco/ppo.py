"""rsl-rl's PPO with its update kept on the device, and on CUDA replayed as a CUDA graph.

rsl-rl's ``PPO.update`` reads values back to the host in every minibatch: the adaptive learning
rate compares the KL divergence with its target in Python, and each loss is summed with
``.item()``. Each read waits for the card, so the host cannot queue the next minibatch's kernels
ahead of it, and a minibatch costs its host-side launch time plus its arithmetic. On the H200 of
docs/performance.md (thirty-fourth session) an update was 20 minibatches of 12 ms each, of which
the arithmetic was about 1.3 ms: half of the training loop's time.

:class:`DevicePPO` computes the same update with the learning rate as a device tensor (its
adaptation a ``torch.where``) and the losses summed on the device, read once per update. One
minibatch — gather, forward, KL test, losses, backward, clipping, Adam step — is a function of
the minibatch's indices alone, so on CUDA it is captured once as a graph (rsl-rl's
:class:`~rsl_rl.utils.CudaGraphCallable`, which its SAC uses the same way) and replayed, which
takes the host's launch cost out of the update. The rollout's policy step (``act``: the actor's
sample, the critic's value) is replayed the same way. The mathematics is rsl-rl's: the same
losses, clipping, permutation and learning-rate rule; tests/test_ppo.py compares the two updates.

Not covered (the constructor refuses them): recurrent models, RND and symmetry augmentation,
which our tasks do not use; ``train.ppo_update=rsl_rl`` selects rsl-rl's own update for them.
"""

from __future__ import annotations

import sys

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.modules import GaussianDistribution
from rsl_rl.utils import CudaGraphCallable
from tensordict import TensorDict

from dexloco.weak_refs import weak_method


# One capture stream per device for the process, where rsl-rl's CudaGraphCallable makes one each:
# torch keeps a cuBLAS workspace per stream until the process ends, so each runner built and
# dropped in a process left its graphs' workspaces allocated (≈ 0.1 GB, docs/performance.md).
# Sharing is safe here: every graph is replayed on the env's stream, one after another.
_CAPTURE_STREAMS: dict[int, torch.cuda.Stream] = {}


def _graph_callable(method, device: str | torch.device) -> CudaGraphCallable:
    """rsl-rl's :class:`CudaGraphCallable` of one of this algorithm's methods, capturing on the
    device's shared stream. The method is held weakly: the algorithm holds the graph, and a cycle
    would keep both (and the rollout storage) until the cycle collector ran."""
    graph = CudaGraphCallable(weak_method(method), str(device))
    graph._stream = _CAPTURE_STREAMS.setdefault(graph._stream.device_index, graph._stream)
    return graph


def _first_line(err: BaseException) -> str:
    return f"{type(err).__name__}: {err}".splitlines()[0]


def _replay(graph: CudaGraphCallable, arg, what: str, device: str | torch.device = "cpu"
            ) -> tuple[dict[str, torch.Tensor] | None, str | None]:
    """``graph(arg)``, or where its capture fails (an op that cannot be captured) ``None`` and the
    reason, said once on stderr; a failure in a warm-up call or a replay is the caller's own error."""
    capturing = graph.graph is None and graph.num_calls >= graph.num_warmup
    stream = torch.cuda.current_stream(device) if capturing and torch.device(device).type == "cuda" else None
    try:
        return graph(arg), None
    except RuntimeError as err:
        if not capturing:
            raise
        # the op that broke the capture raised first; ending the capture then raised this one
        reason = _first_line(err) + (f" (first: {_first_line(err.__context__)})" if err.__context__ else "")
        if stream is not None:
            _recover_from_failed_capture(stream)
        print(f"[dexloco] {what} could not be captured as a CUDA graph ({reason}); running it op by op",
              file=sys.stderr, flush=True)
        return None, reason


def _recover_from_failed_capture(stream: torch.cuda.Stream) -> None:
    """Undo what a capture that raised leaves behind. ``torch.cuda.graph`` restores the caller's
    stream only when the capture ends cleanly, so the op-by-op fallback would run on the capture
    stream, unordered with the env's work; and torch (2.11 at least) marks its CUDA generator as
    capturing when a capture begins and unmarks it only when one ends cleanly, so every later random
    op would fail ("Offset increment outside graph capture"). One clean capture unmarks it."""
    torch.cuda.set_stream(stream)
    torch.cuda.synchronize(stream.device)
    scratch = torch.zeros(1, device=stream.device)
    with torch.cuda.graph(torch.cuda.CUDAGraph()):
        scratch.add_(1.0)
    torch.cuda.synchronize(stream.device)


class DevicePPO(PPO):
    """PPO whose update reads nothing back to the host until its end.

    Args:
        cuda_graph: replay each minibatch and the rollout's policy step as CUDA graphs (on CUDA,
            single process); otherwise, and on a CPU or with several GPUs, run them op by op.
        *args, **kwargs: rsl-rl's :class:`~rsl_rl.algorithms.PPO` arguments.
    """

    def __init__(self, *args, cuda_graph: bool = True, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        unsupported = [name for name, used in (("recurrent models", self.actor.is_recurrent or self.critic.is_recurrent),
                                               ("RND", self.rnd is not None), ("symmetry", self.symmetry is not None))
                       if used]
        if unsupported:
            raise ValueError(f"the device-side PPO update does not support {', '.join(unsupported)}; "
                             "set train.ppo_update=rsl_rl")
        if not isinstance(self.optimizer, (torch.optim.Adam, torch.optim.AdamW)):
            raise ValueError("the device-side PPO update needs Adam or AdamW (a capturable optimiser)")
        on_cuda = torch.device(self.device).type == "cuda"
        # NCCL's all-reduce inside a captured graph is left out: with several GPUs the update runs
        # op by op, still without host reads (the KL is all-reduced on the device)
        self.use_cuda_graph = cuda_graph and on_cuda and not self.is_multi_gpu
        # the graphed policy step draws Gaussian actions itself (_policy_step); other distributions
        # sample as rsl-rl does, op by op
        self.graph_policy_step = self.use_cuda_graph and isinstance(self.actor.distribution, GaussianDistribution)
        self._lr = torch.tensor(float(self.learning_rate), device=self.device)
        self._graph: CudaGraphCallable | None = None
        self._graph_inputs: tuple[int, ...] = ()
        self._graph_failed: str | None = None
        self._advantages: torch.Tensor | None = None
        self._data: dict[str, object] = {}
        self._act_graph: CudaGraphCallable | None = None
        self._act_failed: str | None = None
        self._install_device_lr()

    # -- optimiser state ---------------------------------------------------------------------

    def _install_device_lr(self) -> None:
        """Point every parameter group at the device learning rate; on CUDA make Adam capturable
        (its step counts on the device), which a graph needs and which reads nothing back."""
        self._lr.fill_(float(self.learning_rate))
        capturable = torch.device(self.device).type == "cuda"
        for group in self.optimizer.param_groups:
            group["lr"] = self._lr
            group["capturable"] = capturable
        for state in self.optimizer.state.values():
            if "step" in state:
                state["step"] = state["step"].to(self.device if capturable else "cpu", torch.float32)
        self._graph = None  # a graph holds the addresses of the state it was captured with

    def save(self) -> dict:
        """rsl-rl's checkpoint, its optimiser state in plain form (a float learning rate, step
        counts on the CPU), so that rsl-rl's own PPO and this one load it alike."""
        saved = super().save()
        state = saved["optimizer_state_dict"]
        state["param_groups"] = [{**g, "lr": float(g["lr"]), "capturable": False} for g in state["param_groups"]]
        state["state"] = {k: {n: (v.detach().to("cpu", torch.float32) if n == "step" else v) for n, v in s.items()}
                          for k, s in state["state"].items()}
        return saved

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        resumed = super().load(loaded_dict, load_cfg, strict)
        self.learning_rate = float(self.optimizer.param_groups[0]["lr"])
        self._install_device_lr()
        return resumed

    # -- the rollout's policy step ---------------------------------------------------------------

    def _set_actor_distribution(self, obs: TensorDict) -> None:
        """Set the actor's output distribution for ``obs`` as its stochastic forward pass does, without
        the sample that pass then draws: ``torch.normal`` checks its std on the host (it reads
        ``std.min() >= 0`` back), which no CUDA graph can hold."""
        self.actor.distribution.update(self.actor.mlp(self.actor.get_latent(obs)))

    @torch.no_grad()
    def _policy_step(self, obs: TensorDict) -> dict[str, torch.Tensor]:
        self._set_actor_distribution(obs)
        mean, std = self.actor.output_distribution_params
        # what Normal.sample computes (standard normal draws, times std, plus mean): the same numbers
        actions = mean + std * torch.randn_like(mean)
        return {"actions": actions, "values": self.critic(obs), "log_prob": self.actor.get_output_log_prob(actions),
                "mean": mean, "std": std}

    def act(self, obs: TensorDict) -> torch.Tensor:
        """rsl-rl's ``act``; on CUDA its forward passes replay as one graph: 24 times an iteration
        they launched the two networks' small kernels one by one, host time in the rollout."""
        if not self.graph_policy_step or self._act_failed is not None:
            return super().act(obs)
        if self._act_graph is None:
            self._act_graph = _graph_callable(self._policy_step, self.device)
        out, self._act_failed = _replay(self._act_graph, obs, "the policy step", self.device)
        if out is None:
            self._act_graph = None
            return super().act(obs)
        t = self.transition
        t.hidden_states = (self.actor.get_hidden_state(), self.critic.get_hidden_state())
        t.actions, t.values, t.actions_log_prob = out["actions"], out["values"], out["log_prob"]
        t.distribution_params = (out["mean"], out["std"])
        t.observations = obs
        return t.actions

    # -- the update ----------------------------------------------------------------------------

    def _flat_storage(self) -> dict[str, object]:
        st = self.storage
        if self._advantages is None or self._advantages.shape != st.advantages.shape:
            self._advantages = torch.empty_like(st.advantages)
        # rsl-rl rebinds the advantages every iteration; a graph reads them from a fixed buffer
        self._advantages.copy_(st.advantages)
        return {
            "observations": st.observations.flatten(0, 1),
            "actions": st.actions.flatten(0, 1),
            "values": st.values.flatten(0, 1),
            "returns": st.returns.flatten(0, 1),
            "old_log_prob": st.actions_log_prob.flatten(0, 1),
            "advantages": self._advantages.flatten(0, 1),
            "old_params": tuple(p.flatten(0, 1) for p in st.distribution_params),
        }

    def _minibatch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """One PPO step on the samples ``idx`` of the rollout; no host reads, so it can be captured."""
        data = self._data
        flat_obs: TensorDict = data["observations"]
        # group by group, so that the gather is plain tensor indexing
        obs = TensorDict({key: value[idx] for key, value in flat_obs.items()}, batch_size=[idx.shape[0]],
                         device=flat_obs.device)
        advantages = data["advantages"][idx]
        if self.normalize_advantage_per_mini_batch and advantages.numel() > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        old_params = tuple(p[idx] for p in data["old_params"])
        with torch.amp.autocast(device_type=torch.device(self.device).type, enabled=self.use_mixed_precision,
                                dtype=torch.bfloat16, cache_enabled=False):
            self._set_actor_distribution(obs)
            log_prob = self.actor.get_output_log_prob(data["actions"][idx])
            values = self.critic(obs)
            new_params = self.actor.output_distribution_params
            entropy = self.actor.output_entropy

            if self.desired_kl is not None and self.schedule == "adaptive":
                with torch.no_grad():
                    kl = self.actor.get_kl_divergence(old_params, new_params).mean()
                    if self.is_multi_gpu:  # every rank then applies the same rule to the same mean
                        torch.distributed.all_reduce(kl, op=torch.distributed.ReduceOp.SUM)
                        kl = kl / self.gpu_world_size
                    lr = self._lr
                    lowered = torch.clamp(lr / 1.5, min=1e-5)
                    raised = torch.clamp(lr * 1.5, max=1e-2)
                    grow = (kl < self.desired_kl / 2.0) & (kl > 0.0)
                    lr.copy_(torch.where(kl > self.desired_kl * 2.0, lowered, torch.where(grow, raised, lr)))

            ratio = torch.exp(log_prob - data["old_log_prob"][idx].squeeze(-1))
            adv = advantages.squeeze(-1)
            surrogate_loss = torch.max(-adv * ratio,
                                       -adv * torch.clamp(ratio, 1.0 - self.clip_param, 1.0 + self.clip_param)).mean()
            returns = data["returns"][idx]
            if self.use_clipped_value_loss:
                old_values = data["values"][idx]
                clipped = old_values + (values - old_values).clamp(-self.clip_param, self.clip_param)
                value_loss = torch.max((values - returns).pow(2), (clipped - returns).pow(2)).mean()
            else:
                value_loss = (returns - values).pow(2).mean()
            entropy_loss = -entropy.mean()
            loss = surrogate_loss + self.value_loss_coef * value_loss + self.entropy_coef * entropy_loss

        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.is_multi_gpu:
            self.reduce_parameters()
        torch.nn.utils.clip_grad_norm_(self.actor.parameters(), self.max_grad_norm)
        torch.nn.utils.clip_grad_norm_(self.critic.parameters(), self.max_grad_norm)
        self.optimizer.step()
        return {"losses": torch.stack([value_loss, surrogate_loss, entropy_loss]).detach().float(),
                "mean_std": new_params[1].detach().mean().float()}

    def _step_fn(self, batch_size: int):
        """The minibatch step as eager calls, or as graph replays where the rollout's tensors stay
        where the graph was captured with them (a new capture if rsl-rl ever moves them)."""
        if not self.use_cuda_graph or self._graph_failed is not None or batch_size % self.num_mini_batches:
            return self._minibatch
        inputs = tuple(t.data_ptr() for t in self._data["observations"].values()) + tuple(
            t.data_ptr() for t in self._data.values() if isinstance(t, torch.Tensor)) + tuple(
            t.data_ptr() for t in self._data["old_params"])
        if self._graph is None or inputs != self._graph_inputs:
            self._graph = _graph_callable(self._minibatch, self.device)
            self._graph_inputs = inputs
        graph = self._graph

        def replay(idx: torch.Tensor) -> dict[str, torch.Tensor]:
            out, self._graph_failed = _replay(graph, idx, "the PPO minibatch", self.device)
            if out is None:
                self._graph = None
                self.optimizer.zero_grad(set_to_none=True)  # the failed capture left its gradients
                return self._minibatch(idx)
            return out
        return replay

    def update(self) -> tuple[dict[str, float], dict[str, float]]:
        self._lr.fill_(float(self.learning_rate))  # a caller may have set the float, as rsl-rl allows
        self._data = self._flat_storage()
        batch_size = self._data["actions"].shape[0]
        step = self._step_fn(batch_size)
        sums = torch.zeros(3, device=self.device)
        out: dict[str, torch.Tensor] = {}
        perm = torch.randperm(batch_size, device=self.device)  # one permutation for all epochs, as rsl-rl
        for _ in range(self.num_learning_epochs):
            for i in range(self.num_mini_batches):
                idx = perm[i * batch_size // self.num_mini_batches:(i + 1) * batch_size // self.num_mini_batches]
                out = step(idx)
                sums += out["losses"]
        obs = self._data["observations"]  # the rollout's observations, flattened once per update
        self._data = {}

        self.actor.update_normalization(obs)
        self.critic.update_normalization(obs)
        updates = self.num_learning_epochs * self.num_mini_batches
        # the last minibatch's policy std, as rsl-rl reports it (read from that step's outputs: after a
        # graph replay the actor's distribution attribute is whichever capture set it last)
        value, surrogate, entropy, lr, std = torch.cat([sums / updates, self._lr.view(1), out["mean_std"].view(1)]).tolist()
        self.learning_rate = lr
        self.storage.clear()
        return ({"value": value, "surrogate": surrogate, "entropy": entropy},
                {"Optimizer/learning_rate": lr, "Model/mean_policy_std": std})

    @property
    def graph_active(self) -> bool:
        """Whether minibatches replay a captured CUDA graph."""
        return self._graph is not None and self._graph.graph is not None

    @property
    def act_graph_active(self) -> bool:
        """Whether the rollout's policy steps replay a captured CUDA graph."""
        return self._act_graph is not None and self._act_graph.graph is not None

    def release_cuda_graphs(self) -> None:
        """Drop the captured graphs (rsl-rl's runner calls this when a distributed run ends)."""
        self._graph = None
        self._act_graph = None
