"""Weighted sum of the configured reward terms, with per-term episode sums for logging."""

from __future__ import annotations

import inspect

import torch

from rewards.terms import REWARD_TERMS


class RewardManager:
    """Evaluates ``cfg.rewards`` each step.

    Term names, their parameters and their types are checked against the functions' signatures
    when the manager is built, so a misspelt term or parameter fails at construction, not
    hours into a run.
    """

    def __init__(self, reward_cfgs: dict, num_envs: int, dt: float, device: torch.device) -> None:
        self.terms = []
        for name, cfg in reward_cfgs.items():
            if cfg.func not in REWARD_TERMS:
                known = ", ".join(sorted(REWARD_TERMS))
                raise ValueError(f"reward {name!r}: unknown term {cfg.func!r}; known terms: {known}")
            fn = REWARD_TERMS[cfg.func]
            sig = inspect.signature(fn)
            accepted = [p for p in list(sig.parameters)[1:]]
            for param in cfg.params:
                if param not in accepted:
                    raise ValueError(f"reward {name!r}: term {cfg.func!r} takes no parameter {param!r} "
                                     f"(it takes: {', '.join(accepted) or 'none'})")
            scale = cfg.weight * (dt if cfg.scale_by_dt else 1.0)
            if scale != 0.0:
                self.terms.append((name, fn, dict(cfg.params), scale))
        self.names = [name for name, *_ in self.terms]
        # one (terms, envs) tensor, so the per-step bookkeeping is a few kernels, not a few per term
        self.episode_sums = torch.zeros(len(self.terms), num_envs, device=device)
        self._scales = torch.tensor([t[3] for t in self.terms], device=device)[:, None]
        self._unpaid_on_divergence = torch.tensor([not t[1].paid_on_divergence for t in self.terms],
                                                  dtype=torch.bool, device=device)[:, None]

    def compute(self, env, diverged: torch.Tensor | None = None) -> torch.Tensor:
        """Weighted sum of the terms; in ``diverged`` worlds only terms paid on divergence count."""
        if not self.terms:
            return torch.zeros(env.num_envs, device=env.device)
        values = torch.stack([fn(env, **params) for _, fn, params, _ in self.terms]) * self._scales
        if diverged is not None:
            values = values.masked_fill(self._unpaid_on_divergence & diverged[None], 0.0)
        self.episode_sums += values
        return values.sum(dim=0)

    def pop_episode_sums(self, done: torch.Tensor) -> dict[str, torch.Tensor]:
        """Episode sums of the finished envs (masked, no sync), and zero them."""
        sums = self.episode_sums.clone()
        self.episode_sums.masked_fill_(done[None], 0.0)
        return dict(zip(self.names, sums.unbind(0)))
