"""The reactive sampling-based pose planner of the hierarchical approach, batched on the device.

A fixed set of candidate torso poses (x, y, h, roll, pitch, yaw) is laid out in a yaw-aligned
frame — the robot's own, as in the paper, or one facing the goal (``planner.frame``) — with x, y,
yaw relative to that frame and h, roll, pitch absolute. A candidate is
*valid* when the torso box at that pose clears the terrain: at every sample point of its
footprint the floor lies below the box's bottom face and the ceiling above its top face — and,
with ``planner.path_checks = P``, also at P evenly spaced points of the straight way from the
robot to it, at the candidate's own height and attitude (the paper checks the candidate only). Among
valid candidates the planner picks the one whose position is closest to the global goal plus a
rotation penalty ``rotation_penalty · (|roll| + |pitch| + |yaw|)``.

Fallback when no candidate is valid: the candidate of least penetration (summed worst floor and
ceiling intrusion), ties broken by the same score, so the robot still heads for the freest pose.

The sample points of every candidate are fixed in the local frame, so the terrain is read once
per replan on a local grid (``grid_resolution``) and each sample point looks up its nearest grid
cell through an index computed at construction. Candidates that differ only in height share
their footprint. The penetration of every (env, candidate) is one Warp kernel, one thread per
(env, shape), in place of a dozen torch gathers, reductions and clamps, each a small launch inside
the graphed env step (docs/performance.md); the scoring and the choice stay in torch.
"""

from __future__ import annotations

import itertools
import math

import torch
import warp as wp

from dexloco.rotations import euler_matrix, rotate_xy, wrap_angle
from dexloco.streams import launch, warp_arrays
from envs.terrain import Terrain

POSE_FIELDS = ("x", "y", "h", "roll", "pitch", "yaw")


@wp.kernel
def _penetration_kernel(floor: wp.array2d(dtype=wp.float32), ceiling: wp.array2d(dtype=wp.float32),
                        bottom_idx: wp.array2d(dtype=wp.int64), bottom_off: wp.array2d(dtype=wp.float32),
                        top_idx: wp.array2d(dtype=wp.int64), top_off: wp.array2d(dtype=wp.float32),
                        shape_start: wp.array(dtype=wp.int32), by_shape: wp.array(dtype=wp.int32),
                        height: wp.array(dtype=wp.float32), out: wp.array2d(dtype=wp.float32)):
    """Penetration (m) of the candidates of shape u in env k: how far the torso box at height h
    reaches below the floor (the highest floor sample less its bottom-face offset, minus h) plus
    above the ceiling, each clamped at 0. One thread per (env, shape), so the band is found once
    for all the shape's heights. The same float operations as the torch formula it replaced: the
    result is bit for bit the same (max and min do not depend on order)."""
    k, u = wp.tid()
    first = shape_start[u]
    last = shape_start[u + 1]
    if wp.isnan(floor[k, 0]):  # the height kernel's answer for an env id outside the batch
        for j in range(first, last):
            out[k, by_shape[j]] = wp.nan
        return
    lowest = floor[k, bottom_idx[u, 0]] - bottom_off[u, 0]  # least trunk height clearing the floor
    for s in range(1, bottom_idx.shape[1]):
        lowest = wp.max(lowest, floor[k, bottom_idx[u, s]] - bottom_off[u, s])
    highest = ceiling[k, top_idx[u, 0]] - top_off[u, 0]  # greatest trunk height under the ceiling
    for s in range(1, top_idx.shape[1]):
        highest = wp.min(highest, ceiling[k, top_idx[u, s]] - top_off[u, s])
    for j in range(first, last):
        c = by_shape[j]
        h = height[c]
        out[k, c] = wp.max(lowest - h, 0.0) + wp.max(h - highest, 0.0)


def candidate_grid(cfg) -> torch.Tensor:
    """All combinations of the config's candidate values, (C, 6) in POSE_FIELDS order (radians)."""
    empty = [name for name in ("x", "y", "heights", "roll_deg", "pitch_deg", "yaw_deg") if not len(getattr(cfg, name))]
    if empty:
        raise ValueError(f"planner.{empty[0]} is empty: every candidate axis needs at least one value")
    deg = math.pi / 180.0
    rows = itertools.product(cfg.x, cfg.y, cfg.heights, [r * deg for r in cfg.roll_deg],
                             [p * deg for p in cfg.pitch_deg], [y * deg for y in cfg.yaw_deg])
    return torch.tensor(list(rows), dtype=torch.float32)


class ReactivePlanner:
    """Chooses, per environment, the valid candidate pose closest to the goal.

    Args:
        cfg: a :class:`cfg.base.PlannerCfg`.
        terrain: the environments' terrain (heights are read from it analytically).
        device: where the planning runs.
        candidates: optional (C, 6) override of the candidate grid.
    """

    def __init__(self, cfg, terrain: Terrain, device: torch.device | str,
                 candidates: torch.Tensor | None = None) -> None:
        self.cfg = cfg
        self.terrain = terrain
        self.device = torch.device(device)
        cand = candidate_grid(cfg) if candidates is None else torch.as_tensor(candidates, dtype=torch.float32)
        if cand.ndim != 2 or cand.shape[1] != 6 or len(cand) == 0:
            raise ValueError(f"candidates must be (C, 6) of {POSE_FIELDS}, got {tuple(cand.shape)}")
        self.candidates = cand.to(self.device)
        length, width, height = cfg.torso_size
        nx, ny = cfg.footprint_samples
        if nx < 2 or ny < 2:
            raise ValueError("footprint_samples must be at least (2, 2): the corners are always checked")
        if cfg.path_checks < 0:
            raise ValueError(f"planner.path_checks must be >= 0, got {cfg.path_checks}")
        sx = torch.linspace(-length / 2, length / 2, nx)
        sy = torch.linspace(-width / 2, width / 2, ny)
        gx, gy = torch.meshgrid(sx, sy, indexing="ij")
        face = torch.stack([gx.flatten(), gy.flatten()], -1)  # (S, 2)
        bottom = torch.cat([face, torch.full((len(face), 1), -height / 2)], -1)
        top = torch.cat([face, torch.full((len(face), 1), height / 2)], -1)
        c = cand.cpu()
        # Height only lifts a pose: validity per "shape" (x, y, roll, pitch, yaw) gives the lowest
        # and highest admissible trunk height at once, and each candidate compares its own h.
        shapes, shape_of = torch.unique(c[:, [0, 1, 3, 4, 5]], dim=0, return_inverse=True)
        rot = euler_matrix(shapes[:, 2], shapes[:, 3], shapes[:, 4])  # (U, 3, 3)
        centre = torch.stack([shapes[:, 0], shapes[:, 1], torch.zeros(len(shapes))], -1)[:, None]
        # the box at the candidate, then at evenly spaced points of the straight way there: a pose
        # that fits but lies behind a pyramid the torso cannot pass is not the way forward
        along = torch.arange(cfg.path_checks + 1, 0, -1) / (cfg.path_checks + 1)  # (P + 1,), 1 first
        centres = along[None, :, None] * centre  # (U, P + 1, 3)
        bottom_pts = (torch.einsum("uij,sj->usi", rot, bottom)[:, None] + centres[:, :, None]).flatten(1, 2)
        top_pts = (torch.einsum("uij,sj->usi", rot, top)[:, None] + centres[:, :, None]).flatten(1, 2)
        pts_xy = torch.cat([bottom_pts[..., :2], top_pts[..., :2]], 1)  # (U, 2S(P + 1), 2)
        res = cfg.grid_resolution
        # The grid's cells are laid from the candidates' own samples and only extended, whole cells
        # at a time, over the way there: each candidate sample reads the same cell with or without
        # path checks, so they can only add penetration (and path_checks=0 is the grid as it was).
        end_xy = torch.cat([bottom_pts[:, :len(face), :2], top_pts[:, :len(face), :2]], 1).reshape(-1, 2)
        all_xy = pts_xy.reshape(-1, 2)
        end_lo, end_hi = end_xy.min(0).values, end_xy.max(0).values
        lo = end_lo - res
        extra_lo = ((end_lo - all_xy.min(0).values) / res).ceil().long()
        extra_hi = ((all_xy.max(0).values - end_hi) / res).ceil().long()
        span = [int(math.ceil((end_hi[d] + res - lo[d]) / res)) + 1 for d in range(2)]
        cells = [torch.arange(-int(extra_lo[d]), span[d] + int(extra_hi[d])) for d in range(2)]
        nxg, nyg = len(cells[0]), len(cells[1])
        grid = torch.stack(torch.meshgrid(lo[0] + res * cells[0], lo[1] + res * cells[1], indexing="ij"), -1).reshape(-1, 2)
        self.grid_local = grid.to(self.device)  # (G, 2)
        ix = (((pts_xy[..., 0] - lo[0]) / res).round().long() + extra_lo[0]).clamp(0, nxg - 1)
        iy = (((pts_xy[..., 1] - lo[1]) / res).round().long() + extra_lo[1]).clamp(0, nyg - 1)
        flat = ix * nyg + iy
        s = bottom_pts.shape[1]
        # The penetration kernel's inputs, made once: per shape the footprint samples' grid cells
        # and face offsets; its candidates, listed shape by shape
        # (by_shape[shape_start[u]:shape_start[u + 1]]); per candidate its h.
        self._num_shapes = len(shapes)
        by_shape = torch.argsort(shape_of, stable=True).int()
        per_shape = torch.bincount(shape_of, minlength=len(shapes))
        shape_start = torch.cat([torch.zeros(1, dtype=torch.long), per_shape.cumsum(0)]).int()
        self._kernel_tables = warp_arrays(
            (flat[:, :s], bottom_pts[..., 2], flat[:, s:], top_pts[..., 2], shape_start, by_shape, c[:, 2]), self.device)
        self._pose_cost = (cfg.rotation_penalty * cand[:, 3:].abs().sum(-1)
                           + 1e-3 * (cand[:, 2] - cfg.preferred_height).abs()).to(self.device)

    @property
    def num_candidates(self) -> int:
        return len(self.candidates)

    def validity(self, env_ids: torch.Tensor, trunk_xy: torch.Tensor, trunk_yaw: torch.Tensor) -> torch.Tensor:
        """Penetration (m) of every candidate, (K, C); 0 means the pose is valid."""
        grid = rotate_xy(self.grid_local.expand(len(env_ids), -1, -1), trunk_yaw) + trunk_xy[:, None]
        floor, ceiling = self.terrain.floor_and_ceiling(env_ids, grid)  # (K, G) each
        out = torch.empty(len(env_ids), self.num_candidates, dtype=torch.float32, device=self.device)
        if out.numel():
            launch(_penetration_kernel, (len(env_ids), self._num_shapes), self.device,
                   inputs=[wp.from_torch(floor), wp.from_torch(ceiling), *self._kernel_tables],
                   outputs=[wp.from_torch(out)])
        return out

    def plan(self, env_ids: torch.Tensor, trunk_xy: torch.Tensor, trunk_yaw: torch.Tensor,
             goal_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Best pose per environment.

        Args:
            env_ids: (K,) terrain indices; trunk_xy (K, 2): the robot now; trunk_yaw (K,): the heading
                of the candidates' frame (the robot's own, or the goal direction: ``planner.frame``);
            goal_xy: (K, 2) the global goal, world frame.

        Returns:
            pose (K, 6): world-frame (x, y, h, roll, pitch, yaw) of the chosen candidate;
            valid (K,): whether it was a valid one (False: the documented fallback).
        """
        penetration = self.validity(env_ids, trunk_xy, trunk_yaw)
        cand_xy = rotate_xy(self.candidates[None, :, :2].expand(len(env_ids), -1, -1), trunk_yaw) + trunk_xy[:, None]
        score = (cand_xy - goal_xy[:, None]).norm(dim=-1) + self._pose_cost  # (K, C)
        valid = penetration <= 0.0
        any_valid = valid.any(dim=1)
        # one argmin for both cases: valid poses rank by score; without any, least penetration wins
        key = torch.where(any_valid[:, None], torch.where(valid, score, torch.full_like(score, float("inf"))),
                          penetration * 1e3 + score)
        best = key.argmin(dim=1)
        chosen = self.candidates[best]
        rows = torch.arange(len(env_ids), device=self.device)
        xy = cand_xy[rows, best]
        # candidates all lie ``x`` ahead: near the goal they would overshoot it, so aim at the goal itself
        near_goal = (goal_xy - trunk_xy).norm(dim=1) < self.cfg.goal_capture_distance
        xy = torch.where(near_goal[:, None], goal_xy, xy)
        pose = torch.stack([xy[:, 0], xy[:, 1], chosen[:, 2], chosen[:, 3], chosen[:, 4],
                            wrap_angle(trunk_yaw + chosen[:, 5])], -1)
        return pose, any_valid
