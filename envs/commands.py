"""What each task tells the robot: global goal, the planner's local goal, or skill commands.

The local goal is kept until the robot comes within ``reach_distance`` of it (the authors'
switch distance) or it grows older than ``max_goal_age_s``; then the planner replaces it.
Planning runs on a fixed stagger: at policy step t the planner evaluates environments
``t mod P, t mod P + P, …`` (P = replan period in steps) and the result is taken where the
current goal is due, so the planner's cost per step is constant and needs no host sync. A
fresh episode's first local goal is the pose straight ahead, refined within P steps.
"""

from __future__ import annotations

import torch

from dexloco.rotations import rotate_xy, wrap_angle
from planners.reactive import ReactivePlanner

MODES = {"global": 2, "local": 2, "skills": 6}
FRAMES = ("body", "goal")


class Commands:
    def __init__(self, cfg, planner_cfg, env, planner: ReactivePlanner) -> None:
        if cfg.mode not in MODES:
            raise ValueError(f"commands.mode must be one of {', '.join(MODES)}, got {cfg.mode!r}")
        if planner_cfg.frame not in FRAMES:
            raise ValueError(f"planner.frame must be one of {', '.join(FRAMES)}, got {planner_cfg.frame!r}")
        self.cfg = cfg
        self.frame = planner_cfg.frame
        self.planner = planner
        n, dev = env.num_envs, env.device
        self.num_commands = MODES[cfg.mode]
        self.period = max(1, int(round(planner_cfg.replan_period_s / env.dt)))
        self.reach_distance = planner_cfg.reach_distance
        self.goal_xy = torch.tensor(env.terrain.goal_xy, device=dev).repeat(n, 1)
        self.local_pose = torch.zeros(n, 6, device=dev)  # world (x, y, h, roll, pitch, yaw)
        self.plan_valid = torch.ones(n, dtype=torch.bool, device=dev)
        self.local_rewarded = torch.zeros(n, dtype=torch.bool, device=dev)
        self.goal_age = torch.zeros(n, dtype=torch.long, device=dev)  # steps since the local goal was set
        self.max_age = max(1, int(round(planner_cfg.max_goal_age_s / env.dt)))
        # the stagger slot lives on the device, so a step captured as a CUDA graph moves it on
        self._tick = torch.zeros((), dtype=torch.long, device=dev)
        self._slot_base = torch.arange(0, n, self.period, device=dev)
        self._ahead = torch.tensor([planner.cfg.x[0] if planner.cfg.x else 0.5, 0.0], device=dev)
        self._default_h = float(sorted(planner.cfg.heights)[len(planner.cfg.heights) // 2])

    @property
    def uses_planner(self) -> bool:
        return self.cfg.mode != "global"

    def frame_yaw(self, trunk_xy: torch.Tensor, trunk_yaw: torch.Tensor, goal_xy: torch.Tensor) -> torch.Tensor:
        """Heading of the frame the candidates are laid out in: the robot's (the paper), or the
        direction to the final goal, so that a robot turned away is led back rather than onwards."""
        if self.frame == "body":
            return trunk_yaw
        to_goal = goal_xy - trunk_xy
        return torch.atan2(to_goal[:, 1], to_goal[:, 0])

    def reset(self, env, mask: torch.Tensor) -> None:
        """Local goal straight ahead (in the planner's frame) of the fresh pose; the staggered replan refines it."""
        yaw = self.frame_yaw(env.trunk_pos[:, :2], env.trunk_yaw, self.goal_xy)
        ahead = rotate_xy(self._ahead.expand(env.num_envs, 1, 2), yaw)[:, 0] + env.trunk_pos[:, :2]
        pose = torch.cat([ahead, torch.full_like(ahead[:, :1], self._default_h), torch.zeros_like(ahead),
                          yaw[:, None]], dim=1)
        self.local_pose = torch.where(mask[:, None], pose, self.local_pose)
        self.local_rewarded &= ~mask
        self.plan_valid |= mask
        # a fresh episode takes the next plan that comes, whatever its stagger slot
        self.goal_age = torch.where(mask, torch.full_like(self.goal_age, self.max_age), self.goal_age)

    def replan_all(self, env) -> None:
        ids = torch.arange(env.num_envs, device=env.device)
        self._replan(env, ids, force=True)

    def near_local_goal(self, env) -> torch.Tensor:
        return (self.local_pose[:, :2] - env.trunk_pos[:, :2]).norm(dim=1) < self.reach_distance

    def due(self, env) -> torch.Tensor:
        """Envs whose local goal should be replaced: reached, or too old."""
        return self.near_local_goal(env) | (self.goal_age >= self.max_age)

    def _replan(self, env, ids: torch.Tensor, force: bool = False) -> None:
        xy, goal = env.trunk_pos[ids, :2], self.goal_xy[ids]
        pose, valid = self.planner.plan(env.terrain_ids[ids], xy, self.frame_yaw(xy, env.trunk_yaw[ids], goal), goal)
        take = torch.ones_like(valid) if force else self.due(env)[ids]
        self.local_pose[ids] = torch.where(take[:, None], pose, self.local_pose[ids])
        self.plan_valid[ids] = torch.where(take, valid, self.plan_valid[ids])
        self.local_rewarded[ids] &= ~take
        self.goal_age[ids] = torch.where(take, torch.zeros_like(self.goal_age[ids]), self.goal_age[ids])

    def slot_ids(self, tick: torch.Tensor | int) -> torch.Tensor:
        """Envs the planner evaluates at stagger slot ``tick``: tick, tick + P, … (mod N).

        Where P does not divide N the last index wraps onto an env of another slot, which is then
        evaluated twice a period; keeping the count fixed keeps the step free of host decisions.
        """
        return (self._slot_base + tick) % len(self.goal_xy)

    def step(self, env) -> None:
        self.goal_age += 1
        if self.uses_planner:
            self._replan(env, self.slot_ids(self._tick))
            self._tick.copy_((self._tick + 1) % self.period)

    def global_distance(self, env) -> torch.Tensor:
        return (self.goal_xy - env.trunk_pos[:, :2]).norm(dim=1)

    def target_world_xy(self) -> torch.Tensor:
        return self.goal_xy if self.cfg.mode == "global" else self.local_pose[:, :2]

    def target_reached(self, env, success: torch.Tensor) -> torch.Tensor:
        """Event flags: the global goal (terminal), or a local goal reached for the first time."""
        if self.cfg.mode == "global":
            return success
        near = self.near_local_goal(env)
        first = near & ~self.local_rewarded
        self.local_rewarded |= near
        return first | success

    def body_xy(self, env, world_xy: torch.Tensor) -> torch.Tensor:
        delta = world_xy - env.trunk_pos[:, :2]
        return rotate_xy(delta[:, None], -env.trunk_yaw)[:, 0]

    def compute(self, env) -> torch.Tensor:
        """The command part of the observation, (N, num_commands)."""
        target = self.body_xy(env, self.target_world_xy())
        if self.cfg.mode != "skills":
            return target
        dist = target.norm(dim=1, keepdim=True)
        # full speed towards the local goal, easing off inside the reach distance
        speed = self.cfg.speed * (dist / self.reach_distance).clamp(max=1.0)
        vxy = target / dist.clamp(min=1e-6) * speed
        yaw_err = wrap_angle(self.local_pose[:, 5] - env.trunk_yaw)
        wz = self.cfg.yaw_rate * (yaw_err / self.cfg.yaw_band).clamp(-1.0, 1.0)
        return torch.cat([vxy, wz[:, None], self.local_pose[:, 2:5]], dim=1)

