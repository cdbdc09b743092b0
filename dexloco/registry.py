"""legged_gym-style task registry: one call pairs a task name with its env class and configs.

    register("confined_hier", ConfinedEnv, hier_env_cfg, hier_train_cfg)
    env = make_env("confined_hier", num_envs=4096, device="cuda")
    train_cfg = make_train_cfg("confined_hier")          # the rsl-rl runner dict

Overrides are dotted keys checked against the dataclass types (``dexloco.config``).
"""

from __future__ import annotations

import difflib
import gc
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from dexloco.config import ConfigError, apply_overrides
from dexloco.managers import wrap_managers


class UnknownTaskError(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


@dataclass(frozen=True)
class TaskSpec:
    name: str
    env_class: type
    env_cfg: Callable[[], Any]
    train_cfg: Callable[[], Any]


_TASKS: dict[str, TaskSpec] = {}
_BUILTIN_MODULES = ("cfg.tasks",)


def register(name: str, env_class: type, env_cfg: Callable[[], Any], train_cfg: Callable[[], Any]) -> None:
    if name in _TASKS and _TASKS[name].env_cfg is not env_cfg:
        raise ValueError(f"task {name!r} is already registered")
    _TASKS[name] = TaskSpec(name, env_class, env_cfg, train_cfg)


def _load_builtin() -> None:
    for module in _BUILTIN_MODULES:
        importlib.import_module(module)


def task_names() -> list[str]:
    _load_builtin()
    return sorted(_TASKS)


def get(task: str) -> TaskSpec:
    _load_builtin()
    if task not in _TASKS:
        close = difflib.get_close_matches(task, _TASKS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise UnknownTaskError(f"unknown task {task!r}{hint}; known tasks: {', '.join(sorted(_TASKS))}")
    return _TASKS[task]


def make_env_cfg(task: str, overrides: dict[str, Any] | None = None, **kw: Any):
    """The task's env config with dotted overrides applied (strictly)."""
    return apply_overrides(get(task).env_cfg(), {**(overrides or {}), **kw})


def make_train_cfg(task: str, overrides: dict[str, Any] | None = None, **kw: Any) -> dict:
    """The rsl-rl OnPolicyRunner dict of a task (PPO, actor, critic, obs_groups)."""
    return apply_overrides(get(task).train_cfg(), {**(overrides or {}), **kw}).to_rsl_rl()


def make_env(task: str, num_envs: int | None = None, device: str = "cpu", overrides: dict[str, Any] | None = None,
             cfg: Any = None, terrain: Any = None, **kw: Any):
    """Build a task's env, wrapped in the managers its config enables.

    Args:
        task: registered name, e.g. ``confined_hier``.
        num_envs: overrides ``cfg.num_envs``.
        overrides / kw: dotted config overrides (``**{"rewards.collision.weight": -2}``).
        cfg: a ready config (e.g. one loaded next to a checkpoint) instead of the task's default.
        terrain: explicit terrains instead of generated ones.
    """
    spec = get(task)
    all_overrides = {**(overrides or {}), **kw}
    if num_envs is not None:
        all_overrides["num_envs"] = num_envs
    env_cfg = apply_overrides(cfg if cfg is not None else spec.env_cfg(), all_overrides)
    try:
        env = wrap_managers(spec.env_class(env_cfg, device=device, terrain=terrain), env_cfg)
    except ConfigError:
        raise
    except ValueError as exc:  # the env's own checks of values the config types cannot express
        raise ConfigError(f"{task}: {exc}") from exc
    # building can leave garbage cycles that hold the frames it ran in, the env's __init__ among
    # them: Warp's code generator keeps the tracebacks of errors it handles while compiling
    # kernels, and a first import of tensordict leaves torch.fx.wrap's frame in a cycle. Left to
    # a rare full collection, they kept the env alive past its last reference (docs/performance.md,
    # sixty-sixth session). They are young: collecting the young generations is enough, and takes
    # microseconds where a full collection takes 0.3 s.
    gc.collect(1)
    return env
