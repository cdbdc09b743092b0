"""Managers that wrap the env: domain randomisation and the goal curriculum.

Each wraps a :class:`~envs.confined.ConfinedEnv` (or another wrapper), registers a reset hook
with the innermost env and a step hook that adds its state to ``extras["log"]``. Attribute
reads and writes pass through to the wrapped env, so rsl-rl sees one ``VecEnv``. The env holds
the hooks weakly (:class:`dexloco.weak_refs.WeakHooks`): keep the outermost wrapper, the one
``registry.make_env`` returns; a wrapper dropped stops acting on the env.
"""

from __future__ import annotations

import math

import torch
from rsl_rl.env import VecEnv

from dexloco import robot


class EnvWrapper(VecEnv):
    """Forwards everything it does not define to the wrapped env."""

    def __init__(self, env) -> None:
        object.__setattr__(self, "env", env)

    def __getattr__(self, name):
        return getattr(self.env, name)

    def __setattr__(self, name, value) -> None:
        if name in type(self).__dict__ or name in self.__dict__:
            object.__setattr__(self, name, value)
        else:
            setattr(self.env, name, value)

    @property
    def unwrapped(self):
        return self.env.unwrapped

    def get_observations(self):
        return self.env.get_observations()

    def step(self, actions):
        return self.env.step(actions)


def _uniform(shape, bounds, env) -> torch.Tensor:
    lo, hi = bounds
    return lo + (hi - lo) * torch.rand(shape, device=env.device, generator=env.generator)


def restitution_to_dampratio(e: torch.Tensor) -> torch.Tensor:
    """Damping ratio of a contact whose bounce keeps a fraction ``e`` of the approach speed.

    A damped spring contact returns with e = exp(−πζ / sqrt(1 − ζ²)); solved for ζ. e = 0 → ζ = 1.
    """
    log_e = torch.log(e.clamp(min=1e-6))
    return torch.where(e <= 1e-6, torch.ones_like(e), -log_e / torch.sqrt(math.pi**2 + log_e**2))


class DomainRandomization(EnvWrapper):
    """Per-world physics randomisation, drawn anew at every reset of a world.

    Trunk mass, motor strength (scales Kp and Kd), joint calibration offsets, friction and
    restitution (all geoms of the world), gravity direction and magnitude; ranges in
    ``cfg.domain_rand``. Values are written into the per-world fields of the MuJoCo-Warp model.
    """

    def __init__(self, env, cfg) -> None:
        super().__init__(env)
        object.__setattr__(self, "dr_cfg", cfg)
        base = self.unwrapped
        sim = base.sim
        m = sim.mj_model
        trunk = m.body(robot.TRUNK).id
        object.__setattr__(self, "_trunk", trunk)
        object.__setattr__(self, "_base_mass", float(m.body_mass[trunk]))
        object.__setattr__(self, "_kp", torch.tensor(m.actuator_gainprm[:, 0], device=base.device, dtype=torch.float32))
        object.__setattr__(self, "_kd", torch.tensor(-m.actuator_biasprm[:, 2], device=base.device, dtype=torch.float32))
        object.__setattr__(self, "_gravity", sim.per_world_gravity())
        object.__setattr__(self, "_state", {})
        base.reset_hooks.append(self._on_reset)
        base.step_hooks.append(self._log)
        self._on_reset(base, torch.ones(base.num_envs, dtype=torch.bool, device=base.device))

    def _on_reset(self, env, mask: torch.Tensor) -> None:
        c, n, sim = self.dr_cfg, env.num_envs, env.sim
        m1 = mask[:, None]
        mass = sim.model_field("body_mass")
        added = _uniform((n,), c.added_trunk_mass, env)
        mass[:, self._trunk] = torch.where(mask, self._base_mass + added, mass[:, self._trunk])
        strength = _uniform((n, 12), c.motor_strength, env)
        gain, bias = sim.model_field("actuator_gainprm"), sim.model_field("actuator_biasprm")
        gain[:, :, 0] = torch.where(m1, self._kp * strength, gain[:, :, 0])
        bias[:, :, 1] = torch.where(m1, -self._kp * strength, bias[:, :, 1])
        bias[:, :, 2] = torch.where(m1, -self._kd * strength, bias[:, :, 2])
        env.joint_offset = torch.where(m1, _uniform((n, 12), c.joint_offset, env), env.joint_offset)
        friction = _uniform((n, 1), c.friction, env)
        fr = sim.model_field("geom_friction")
        fr[:, :, 0] = torch.where(m1, friction.expand(-1, fr.shape[1]), fr[:, :, 0])
        damp = restitution_to_dampratio(_uniform((n, 1), c.restitution, env))
        solref = sim.model_field("geom_solref")
        solref[:, :, 1] = torch.where(m1, damp.expand(-1, solref.shape[1]), solref[:, :, 1])
        tilt = _uniform((n,), c.gravity_tilt, env)
        heading = _uniform((n,), (-math.pi, math.pi), env)
        magnitude = 9.81 * _uniform((n,), c.gravity_scale, env)
        g = torch.stack([torch.sin(tilt) * torch.cos(heading), torch.sin(tilt) * torch.sin(heading),
                         -torch.cos(tilt)], 1) * magnitude[:, None]
        self._gravity[:] = torch.where(m1, g.to(self._gravity.dtype), self._gravity)
        self._state.update(added_mass=mass[:, self._trunk] - self._base_mass, friction=fr[:, 0, 0],
                           motor_strength=gain[:, :, 0].mean(1) / self._kp.mean(),
                           gravity=self._gravity.norm(dim=1))

    def _log(self, env, extras: dict) -> None:
        for name, value in self._state.items():
            extras["log"][f"DomainRand/{name}"] = value.mean()


class GoalCurriculum(EnvWrapper):
    """Per-environment goal distance, moved out when the env's current goals are mostly reached.

    The goal sits ``distance`` metres ahead of the start (the paper's x_g), starting at
    ``start_distance``. After at least ``min_episodes`` episodes at one distance, an env whose
    success rate there exceeds ``success_threshold`` moves ``step`` metres further, up to the
    terrain's own goal; its statistics then restart. The rate counts about the last ``window``
    episodes: beyond that many, both counts shrink by the same factor at each new episode.
    """

    def __init__(self, env, cfg) -> None:
        super().__init__(env)
        base = self.unwrapped
        n, dev = base.num_envs, base.device
        start = torch.tensor(base.terrain.start_xy, device=dev)
        goal = torch.tensor(base.terrain.goal_xy, device=dev)
        max_distance = float((goal - start).norm())
        if cfg.window < max(cfg.min_episodes, 1):
            raise ValueError(f"curriculum.window must be >= curriculum.min_episodes ({cfg.min_episodes}), got {cfg.window}")
        if not 0 < cfg.start_distance <= max_distance:
            raise ValueError(f"curriculum.start_distance must be in (0, {max_distance:.2f}], got {cfg.start_distance}")
        for name, value in (("cur_cfg", cfg), ("_start", start), ("_direction", (goal - start) / max_distance),
                            ("max_distance", max_distance),
                            ("distance", torch.full((n,), cfg.start_distance, device=dev)),
                            ("episodes", torch.zeros(n, device=dev)), ("successes", torch.zeros(n, device=dev))):
            object.__setattr__(self, name, value)
        base.reset_hooks.insert(0, self._on_reset)
        base.step_hooks.append(self._log)
        self._restart_goals(base)

    def _restart_goals(self, base) -> None:
        """Every env's goal at its distance now, with its plan and observation to match."""
        self._place_goals(base, torch.ones(base.num_envs, dtype=torch.bool, device=base.device))
        if base.command_manager.uses_planner:
            base.command_manager.replan_all(base)
        base._update_commands()
        base._obs = base._observe()

    def _on_reset(self, env, mask: torch.Tensor) -> None:
        if env.common_step_counter > 0:  # the initial reset ends no episode
            self.update(mask & ~env.shortened_episode, env.success)
        self._place_goals(env, mask)

    def update(self, finished: torch.Tensor, success: torch.Tensor) -> None:
        """Count finished episodes and promote the envs whose success rate passed the threshold."""
        c = self.cur_cfg
        self.episodes += finished.float()
        self.successes += (finished & success).float()
        fade = c.window / self.episodes.clamp(min=c.window)  # 1 wherever no more than window episodes
        self.episodes.mul_(fade)
        self.successes.mul_(fade)
        rate = self.successes / self.episodes.clamp(min=1.0)
        promote = finished & (self.episodes >= c.min_episodes) & (rate > c.success_threshold)
        self.distance[:] = torch.where(promote, (self.distance + c.step).clamp(max=self.max_distance), self.distance)
        self.episodes.masked_fill_(promote, 0.0)
        self.successes.masked_fill_(promote, 0.0)

    def _place_goals(self, env, mask: torch.Tensor) -> None:
        goal = self._start + self.distance[:, None] * self._direction
        cm = env.command_manager
        cm.goal_xy = torch.where(mask[:, None], goal, cm.goal_xy)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Per-env distances and their episode counts, for a checkpoint."""
        return {"distance": self.distance.cpu(), "episodes": self.episodes.cpu(), "successes": self.successes.cpu()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Continue a saved curriculum. With another number of envs, each env draws its distance
        from the saved ones (seeded) and its counts restart; the goals are placed at once. No
        distance goes below this run's ``start_distance``, so raising it on resume moves every
        env at least that far out."""
        base = self.unwrapped
        n, dev = base.num_envs, base.device
        saved = state["distance"].to(dev, torch.float32).clamp(self.cur_cfg.start_distance, self.max_distance)
        if len(saved) == n:
            self.distance[:] = saved
            self.episodes[:] = state["episodes"].to(dev)
            self.successes[:] = state["successes"].to(dev)
        else:
            gen = torch.Generator().manual_seed(int(base.cfg.seed))
            self.distance[:] = saved[torch.randint(len(saved), (n,), generator=gen).to(dev)]
            self.episodes.zero_()
            self.successes.zero_()
        self._restart_goals(base)

    def _log(self, env, extras: dict) -> None:
        extras["log"]["Curriculum/goal_distance"] = self.distance.mean()
        extras["log"]["Curriculum/at_final_goal"] = (self.distance >= self.max_distance - 1e-6).float().mean()


def find_manager(env, kind: type):
    """The wrapper of type ``kind`` in ``env``'s stack, or None."""
    while env is not None:
        if isinstance(env, kind):
            return env
        env = env.__dict__.get("env")
    return None


def wrap_managers(env, cfg):
    """Wrap ``env`` in the managers its config enables (randomisation inside, curriculum outside)."""
    if cfg.domain_rand.enabled:
        env = DomainRandomization(env, cfg.domain_rand)
    if cfg.curriculum.enabled:
        env = GoalCurriculum(env, cfg.curriculum)
    return env
