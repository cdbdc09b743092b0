"""The confined-space Go1 task: an rsl-rl ``VecEnv`` over the batched MuJoCo-Warp tunnel.

The env composes the pieces that live in their own modules — terrain (:mod:`envs.terrain`),
physics (:mod:`envs.tunnel`, :mod:`dexloco.sim`), commands and planner (:mod:`envs.commands`,
:mod:`planners.reactive`), observations (:mod:`envs.observations`) and reward terms
(:mod:`rewards`) — and owns only the episode bookkeeping. Managers (domain randomisation, goal
curriculum; :mod:`dexloco.managers`) wrap it and hook into its resets.

Episodes end on success (trunk within ``termination.goal_distance`` of the global goal), on a
fall (trunk below ``min_trunk_height`` or upside down), on a NaN state, or at the time limit,
which rsl-rl sees as a time-out rather than a failure. Finished envs reset inside ``step`` with
masked writes, so a step never waits on the host.
"""

from __future__ import annotations

import math

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from dexloco import robot
from dexloco.cuda_graph import GraphedStep
from dexloco.rotations import euler_from_quat, quat_from_euler, quat_rotate_inverse
from dexloco.sim import PoolSizes, torch_device
from dexloco.weak_refs import WeakHooks
from envs import terrain as T
from envs.commands import Commands
from envs.observations import ObservationBuilder, scan_points
from dexloco.sim_mujoco import build_mujoco_sim
from envs.tunnel import build_batched_sim
from planners.reactive import ReactivePlanner
from rewards.manager import RewardManager

_FOOT_COLUMNS = robot.part_columns(robot.FEET)

# Model fields that managers may write per world (domain randomisation).
RANDOMISABLE_FIELDS = ("body_mass", "geom_friction", "geom_solref", "actuator_gainprm", "actuator_biasprm")


def terrain_for(cfg) -> T.Terrain:
    """The training terrains a config asks for: its file, or its level mix over ``num_envs``."""
    tc = cfg.terrain
    if tc.file:
        terrain = T.Terrain.load(tc.file)
        if terrain.num_envs < cfg.num_envs:
            raise ValueError(f"terrain file {tc.file} holds {terrain.num_envs} environments, "
                             f"fewer than num_envs={cfg.num_envs}")
        return terrain.subset(range(cfg.num_envs))
    return T.generate(level_counts(tc.levels, cfg.num_envs), seed=tc.seed, wall_y=tc.wall_y, ceiling_z=tc.ceiling_z)


def max_episode_length(cfg) -> int:
    """Policy steps in one full-length episode of an env built from ``cfg`` (the time limit)."""
    if cfg.sim.decimation < 1:
        raise ValueError(f"sim.decimation must be >= 1, got {cfg.sim.decimation}")
    if cfg.termination.episode_length_s <= 0:
        raise ValueError(f"termination.episode_length_s must be positive, got {cfg.termination.episode_length_s}")
    return int(math.ceil(cfg.termination.episode_length_s / (robot.TIMESTEP * cfg.sim.decimation)))


BACKENDS = ("auto", "warp", "mujoco")


def resolve_backend(name: str, device: torch.device) -> str:
    """``auto`` is MuJoCo-Warp on CUDA and MuJoCo C threads on a machine without it."""
    if name not in BACKENDS:
        raise ValueError(f"sim.backend must be one of {', '.join(BACKENDS)}, got {name!r}")
    if name == "auto":
        return "warp" if device.type == "cuda" else "mujoco"
    if name == "mujoco" and device.type != "cpu":
        raise ValueError("sim.backend=mujoco steps on CPU threads: use device=cpu (or sim.backend=warp)")
    return name


def level_counts(weights: dict[str, float], total: int) -> dict[str, int]:
    """Split ``total`` environments over levels in proportion to ``weights`` (largest remainders)."""
    if total < 1:
        raise ValueError(f"num_envs must be >= 1, got {total}")
    if not weights or any(w < 0 for w in weights.values()) or sum(weights.values()) <= 0:
        raise ValueError(f"terrain.levels must hold non-negative weights with a positive sum, got {weights}")
    s = sum(weights.values())
    raw = {k: total * w / s for k, w in weights.items()}
    counts = {k: int(math.floor(v)) for k, v in raw.items()}
    for k in sorted(raw, key=lambda k: raw[k] - counts[k], reverse=True)[: total - sum(counts.values())]:
        counts[k] += 1
    return counts


class ConfinedEnv(VecEnv):
    """N Go1s, each in its own pyramid tunnel, stepped together.

    Public state read by reward terms and observations (all (N, ...) tensors on ``device``):
    ``trunk_pos``, ``trunk_quat``, ``trunk_yaw``/``trunk_roll``/``trunk_pitch``, ``trunk_height``,
    ``base_lin_vel``/``base_ang_vel`` (body frame), ``projected_gravity``, ``joint_pos``,
    ``joint_pos_measured`` (with calibration offsets), ``joint_vel``, ``joint_acc``, ``torques``,
    ``contacts`` (N, 17) over ``robot.CONTACT_PARTS``, ``actions``/``last_actions``, ``commands``,
    ``target_body_xy``, ``target_reached``, ``success``, ``fell``, and the gait's
    ``feet_air_time`` / ``feet_touchdown`` / ``feet_touchdown_air_time`` (N, 4) over ``robot.FEET``.
    """

    def __init__(self, cfg, device: str = "cpu", terrain: T.Terrain | None = None) -> None:
        self.cfg = cfg
        self.device = torch_device(device)
        self.num_envs = cfg.num_envs
        self.num_actions = 12
        self.dt = robot.TIMESTEP * cfg.sim.decimation
        self.max_episode_length = max_episode_length(cfg)
        self.generator = torch.Generator(device=self.device).manual_seed(int(cfg.seed))
        self.terrain = terrain_for(cfg) if terrain is None else terrain
        if self.terrain.num_envs < self.num_envs:
            raise ValueError(f"{self.terrain.num_envs} terrains for {self.num_envs} envs")
        self.terrain_ids = torch.arange(self.num_envs, device=self.device)
        self.backend = resolve_backend(cfg.sim.backend, self.device)
        if self.backend == "warp":
            self.sim, _ = build_batched_sim(
                self.terrain, self.num_envs, str(self.device), extra_batched=RANDOMISABLE_FIELDS,
                decimation=cfg.sim.decimation, pools=PoolSizes(cfg.sim.nconmax, cfg.sim.njmax))
        else:
            self.sim = build_mujoco_sim(self.terrain, self.num_envs, decimation=cfg.sim.decimation,
                                        nthread=cfg.sim.threads or None)
        self.planner = ReactivePlanner(cfg.planner, self.terrain, self.device)
        self.command_manager = Commands(cfg.commands, cfg.planner, self, self.planner)
        self.observation_builder = ObservationBuilder(cfg.observations, self.command_manager.num_commands, self.device)
        self.reward_manager = RewardManager(cfg.rewards, self.num_envs, self.dt, self.device)
        self.scan_local = scan_points(cfg.observations).to(self.device)
        # hook(env, mask) after a reset and hook(env, extras) after a step; the managers' methods,
        # held weakly so that env and wrapper do not keep each other alive (dexloco.weak_refs)
        self.reset_hooks = WeakHooks()
        self.step_hooks = WeakHooks()

        n, dev = self.num_envs, self.device
        self.default_joint_pos = torch.tensor(robot.STANDING_POSE, dtype=torch.float32, device=dev)
        # constants made once: a host-to-device copy inside step() would wait for the GPU
        self._down = torch.tensor([0.0, 0.0, -1.0], device=dev).expand(n, 3)
        self._start_xy = torch.tensor(self.terrain.start_xy, device=dev)
        m = self.sim.mj_model
        limits = torch.tensor(m.jnt_range[1:], dtype=torch.float32, device=dev)  # skip the free joint
        mid, half = limits.mean(1), (limits[:, 1] - limits[:, 0]) / 2
        self.soft_joint_limits = torch.stack([mid - 0.9 * half, mid + 0.9 * half], 1)[None].expand(n, -1, -1)
        self.joint_offset = torch.zeros(n, 12, device=dev)  # calibration error, set by domain randomisation
        self.episode_length_buf = torch.zeros(n, dtype=torch.long, device=dev)
        # episodes started part-way by randomise_episode_ages: left out of the statistics
        self.shortened_episode = torch.zeros(n, dtype=torch.bool, device=dev)
        self.actions = torch.zeros(n, 12, device=dev)
        self.last_actions = torch.zeros(n, 12, device=dev)
        self._last_joint_vel = torch.zeros(n, 12, device=dev)
        self.feet_air_time = torch.zeros(n, 4, device=dev)  # s since each foot left the ground
        self.feet_touchdown = torch.zeros(n, 4, dtype=torch.bool, device=dev)  # landed this step
        self.feet_touchdown_air_time = torch.zeros(n, 4, device=dev)  # the flight that just ended, else 0
        self.success = torch.zeros(n, dtype=torch.bool, device=dev)
        self.fell = torch.zeros(n, dtype=torch.bool, device=dev)
        self._episode_return = torch.zeros(n, device=dev)
        self.target_reached = torch.zeros(n, dtype=torch.bool, device=dev)
        self.episode_stats = EpisodeStats(dev)
        self.nan_resets = torch.zeros((), dtype=torch.long, device=dev)
        self.level_ids = self.terrain.level_ids[: n].to(dev)
        self.common_step_counter = 0
        # launch-bound on a GPU: ~850 small kernels a step besides the physics (docs/performance.md)
        use_graph = cfg.sim.cuda_graph and self.backend == "warp" and self.device.type == "cuda"
        self._graphed = GraphedStep(self, self._step_eager) if use_graph else None

        all_envs = torch.ones(n, dtype=torch.bool, device=dev)
        self._reset(all_envs)
        self.sim.forward()
        self._update_state()
        self.command_manager.replan_all(self)
        self._update_commands()
        self._obs = self._observe()

    @property
    def unwrapped(self) -> ConfinedEnv:
        return self

    # ------------------------------------------------------------------ VecEnv
    def get_observations(self) -> TensorDict:
        return self._obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        if self._graphed is not None:
            return self._graphed(actions)
        return self._step_eager(actions)

    def _step_eager(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        clip = self.cfg.action_clip
        self.last_actions = self.actions
        self.actions = actions.to(self.device).clamp(-clip, clip)
        # calibration error: the motor reaches the target in its own, offset, joint coordinates
        targets = self.default_joint_pos + self.cfg.action_scale * self.actions - self.joint_offset
        self.sim.ctrl[:] = targets
        self.sim.step()
        self.episode_length_buf += 1
        self.common_step_counter += 1

        self._update_state()
        nan = self.sim.nan_worlds()
        distance = self.command_manager.global_distance(self)
        self.success = (distance < self.cfg.termination.goal_distance) & ~nan
        self.target_reached = self.command_manager.target_reached(self, self.success)
        self.command_manager.step(self)  # after the check: a reached local goal is paid, then replaced
        self._update_commands()
        tc = self.cfg.termination
        up_z = -self.projected_gravity[:, 2]
        fell = ((self.trunk_pos[:, 2] < tc.min_trunk_height) | (up_z < tc.min_up_z)) & ~nan
        self.fell = fell | nan  # for the reward: a diverged world is charged as a fall
        terminated = self.success | fell | nan
        time_out = (self.episode_length_buf >= self.max_episode_length) & ~terminated

        rewards = self.reward_manager.compute(self, diverged=nan)
        dones = terminated | time_out
        self._episode_return += rewards

        log = self._episode_log(dones, fell, nan)
        extras = {"time_outs": time_out, "log": log}
        for hook in self.step_hooks:
            hook(self, extras)
        self._reset(dones)
        self._update_commands()
        self._obs = self._observe()
        return self._obs, rewards, dones, extras

    # ------------------------------------------------------------------ internals
    def _update_state(self, with_contacts: bool = True) -> None:
        """Read the simulation; ``with_contacts=False`` after a reset, which leaves contacts as they were."""
        sim, f32 = self.sim, torch.float32  # the MuJoCo C backend holds float64: one cast here
        self.trunk_pos = sim.trunk_pos.to(f32)
        self.trunk_quat = sim.trunk_quat.to(f32)
        self.trunk_height = self.trunk_pos[:, 2]
        self.base_lin_vel = quat_rotate_inverse(self.trunk_quat, sim.trunk_lin_vel.to(f32))
        self.base_ang_vel = sim.trunk_ang_vel.to(f32)
        self.projected_gravity = quat_rotate_inverse(self.trunk_quat, self._down)
        self.trunk_roll, self.trunk_pitch, self.trunk_yaw = euler_from_quat(self.trunk_quat)
        self.joint_pos = sim.joint_pos.to(f32)
        self.joint_pos_measured = self.joint_pos + self.joint_offset
        self.joint_vel = sim.joint_vel.to(f32)
        self.joint_acc = (self.joint_vel - self._last_joint_vel) / self.dt
        self._last_joint_vel = self.joint_vel.clone()
        self.torques = sim.actuator_force.to(f32)
        if with_contacts:
            self.contacts = sim.contact_flags()
            self._update_feet()

    def _update_feet(self) -> None:
        on_ground = self.contacts[:, _FOOT_COLUMNS]
        air = self.feet_air_time + self.dt
        self.feet_touchdown = on_ground & (self.feet_air_time > 0)
        self.feet_touchdown_air_time = torch.where(self.feet_touchdown, air, torch.zeros_like(air))
        self.feet_air_time = torch.where(on_ground, torch.zeros_like(air), air)

    def _update_commands(self) -> None:
        cm = self.command_manager
        self.commands = cm.compute(self)
        self.target_body_xy = cm.body_xy(self, cm.target_world_xy())

    def _observe(self) -> TensorDict:
        groups = self.observation_builder.compute(self)
        return TensorDict(groups, batch_size=[self.num_envs], device=self.device)

    def _start_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        rc, n, dev, g = self.cfg.reset, self.num_envs, self.device, self.generator

        def uniform(shape, scale):
            return (torch.rand(shape, device=dev, generator=g) * 2 - 1) * scale

        xy = self._start_xy + uniform((n, 2), rc.start_xy_noise)
        yaw = uniform((n,), rc.yaw_noise)
        zero = torch.zeros(n, device=dev)
        quat = quat_from_euler(zero, zero, yaw)
        joints = self.default_joint_pos + uniform((n, 12), rc.joint_pos_noise)
        qpos = torch.cat([xy, torch.full((n, 1), rc.trunk_height, device=dev), quat, joints], dim=1)
        return qpos, torch.zeros(n, self.sim.mj_model.nv, device=dev)

    def _reset(self, mask: torch.Tensor) -> None:
        """Reset the masked envs (a no-op where the mask is False); no host synchronisation."""
        qpos, qvel = self._start_state()
        self.sim.reset_masked(mask, qpos, qvel)
        m1 = mask[:, None]
        self.actions = torch.where(m1, torch.zeros_like(self.actions), self.actions)
        self.last_actions = torch.where(m1, torch.zeros_like(self.last_actions), self.last_actions)
        self._last_joint_vel = torch.where(m1, torch.zeros_like(self._last_joint_vel), self._last_joint_vel)
        self.feet_air_time = torch.where(m1, torch.zeros_like(self.feet_air_time), self.feet_air_time)
        self.episode_length_buf = torch.where(mask, torch.zeros_like(self.episode_length_buf), self.episode_length_buf)
        for hook in self.reset_hooks:
            hook(self, mask)
        self.shortened_episode.logical_and_(~mask)  # in place: a graphed step holds this tensor
        self._update_state(with_contacts=False)
        self.command_manager.reset(self, mask)

    def randomise_episode_ages(self) -> None:
        """Move every env to a random point of its current episode, uniform over the time limit,
        as rsl-rl's ``init_at_random_ep_len`` does, so that the envs' time-outs do not come all at
        once: after a resume every env starts together, and a policy that rarely falls kept them
        in step, the training success rate dipping once per episode length for about eight of
        them (docs/experiments.md, seventy-sixth session). Written in place (a graphed step
        holds the buffer); drawn from the env's seeded generator. The episodes this shortens end
        early by time-out, not by the policy's doing: they are left out of the episode statistics
        and the goal curriculum (rsl-rl still learns from their steps, a time-out bootstrapped)."""
        ages = torch.randint(self.max_episode_length, (self.num_envs,), device=self.device, generator=self.generator)
        self.episode_length_buf.copy_(ages)
        self.shortened_episode.fill_(True)

    def _episode_log(self, done: torch.Tensor, fell: torch.Tensor, nan: torch.Tensor) -> dict[str, torch.Tensor]:
        values = {f"Episode_Reward/{name}": sums for name, sums in self.reward_manager.pop_episode_sums(done).items()}
        success = self.success.float()
        values.update({"Episode/return": self._episode_return, "Episode/success_rate": success,
                       "Episode/fall_rate": fell.float(), "Episode/length_s": self.episode_length_buf.float() * self.dt})
        counted = done & ~self.shortened_episode
        masks = {name: counted for name in values}
        for k, level in enumerate(T.LEVELS):
            values[f"Episode/success_rate_{level}"] = success
            masks[f"Episode/success_rate_{level}"] = counted & (self.level_ids == k)
        self.episode_stats.update(values, masks)
        self._episode_return.masked_fill_(done, 0.0)
        self.nan_resets += nan.sum()
        log = self.episode_stats.values
        log["Episode/nan_resets"] = self.nan_resets
        log["Planner/valid_fraction"] = self.command_manager.plan_valid.float().mean()
        return log


class EpisodeStats:
    """Running means over recently finished episodes, kept on the device.

    Each step blends the mean of the episodes that just ended into the running value with weight
    n / (n + horizon), so the figure tracks the last few hundred episodes without a host sync.
    All figures are updated together as one (figures, envs) tensor: a handful of kernels per step
    however many figures are logged.
    """

    def __init__(self, device: torch.device, horizon: float = 256.0) -> None:
        self.device = device
        self.horizon = horizon
        self.names: list[str] = []
        self._values = torch.zeros(0, device=device)
        self._counts = torch.zeros(0, device=device)

    @property
    def values(self) -> dict[str, torch.Tensor]:
        """Figure name -> running mean (a 0-d device tensor)."""
        return dict(zip(self.names, self._values.unbind(0)))

    def floats(self) -> dict[str, float]:
        """Figure name -> running mean, read from the device in one transfer."""
        return dict(zip(self.names, self._values.tolist()))

    def update(self, values: dict[str, torch.Tensor], masks: dict[str, torch.Tensor]) -> None:
        """Blend in ``values[name]`` (N,) over the envs where ``masks[name]`` (N,) is True."""
        names = list(values)
        if not self.names:
            self.names = names
            self._values = torch.zeros(len(names), device=self.device)
            self._counts = torch.zeros(len(names), device=self.device)
        elif names != self.names:
            raise ValueError(f"episode figures changed from {self.names} to {names}")
        v = torch.stack([values[k] for k in names])
        m = torch.stack([masks[k] for k in names]).float()
        n = m.sum(dim=1)
        mean = (v * m).sum(dim=1) / n.clamp(min=1.0)
        # the first episodes seen set the value outright; later ones blend in
        w = torch.where(self._counts == 0, (n > 0).float(), n / (n + self.horizon))
        self._counts += n
        self._values = self._values + w * (mean - self._values)
