"""Observation groups of the confined task: the paper's o = (g, q, q̇, h, c) and a privileged critic."""

from __future__ import annotations

import torch

from dexloco.rotations import rotate_xy


def scan_points(cfg) -> torch.Tensor:
    """(len(scan_x) · len(scan_y), 2) scandot offsets in the yaw-aligned trunk frame, x-major."""
    xs = torch.tensor(cfg.scan_x, dtype=torch.float32)
    ys = torch.tensor(cfg.scan_y, dtype=torch.float32)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    return torch.stack([gx.flatten(), gy.flatten()], -1)


def scandots(env) -> torch.Tensor:
    """Floor then ceiling heights relative to the trunk at the scandots, (N, 2P)."""
    pts = rotate_xy(env.scan_local.expand(env.num_envs, -1, -1), env.trunk_yaw) + env.trunk_pos[:, None, :2]
    floor, ceiling = env.terrain.floor_and_ceiling(env.terrain_ids, pts)
    z = env.trunk_pos[:, 2:3]
    return torch.cat([floor - z, ceiling - z], dim=1)


class ObservationBuilder:
    """Builds the ``policy`` and ``critic`` groups; noise is drawn from the env's generator."""

    def __init__(self, cfg, num_commands: int, device: torch.device) -> None:
        self.cfg = cfg
        n_scan = len(cfg.scan_x) * len(cfg.scan_y)
        self.policy_dim = 3 + 12 + 12 + 2 * n_scan + num_commands
        noise = [cfg.gravity_noise] * 3 + [cfg.joint_pos_noise * cfg.joint_pos_scale] * 12 \
            + [cfg.joint_vel_noise * cfg.joint_vel_scale] * 12 + [cfg.height_noise * cfg.height_scale] * (2 * n_scan) \
            + [0.0] * num_commands
        self.noise_scale = torch.tensor(noise, device=device)

    def policy_terms(self, env) -> torch.Tensor:
        c = self.cfg
        return torch.cat([
            env.projected_gravity,
            (env.joint_pos_measured - env.default_joint_pos) * c.joint_pos_scale,
            env.joint_vel * c.joint_vel_scale,
            scandots(env) * c.height_scale,
            env.commands * c.command_scale,
        ], dim=1)

    def compute(self, env, training_noise: bool = True) -> dict[str, torch.Tensor]:
        clean = self.policy_terms(env)
        policy = clean
        if self.cfg.noise and training_noise:
            u = torch.rand(clean.shape, device=clean.device, generator=env.generator) * 2 - 1
            policy = clean + u * self.noise_scale
        critic = torch.cat([clean, env.base_lin_vel * self.cfg.lin_vel_scale,
                            env.base_ang_vel * self.cfg.ang_vel_scale, env.contacts.float()], dim=1)
        clip = self.cfg.clip
        return {"policy": policy.clamp(-clip, clip), "critic": critic.clamp(-clip, clip)}
