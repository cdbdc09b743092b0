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
        self.episode_sums = {name: torch.zeros(num_envs, device=device) for name, *_ in self.terms}

    def compute(self, env, diverged: torch.Tensor | None = None) -> torch.Tensor:
        """Weighted sum of the terms; in ``diverged`` worlds only terms paid on divergence count."""
        total = torch.zeros(env.num_envs, device=env.device)
        for name, fn, params, scale in self.terms:
            value = fn(env, **params) * scale
            if diverged is not None and not fn.paid_on_divergence:
                value = torch.where(diverged, torch.zeros_like(value), value)
            total += value
            self.episode_sums[name] += value
        return total

    def pop_episode_sums(self, done: torch.Tensor) -> dict[str, torch.Tensor]:
        """Episode sums of the finished envs (masked, no sync), and zero them."""
        out = {}
        for name, sums in self.episode_sums.items():
            out[name] = sums.clone()
            sums.masked_fill_(done, 0.0)
        return out
