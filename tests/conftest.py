"""Session-wide simulations: Warp specialises kernels on model shape, so tests share a few."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from dexloco import robot
from dexloco.sim import BatchedSim, flat_floor_spec
from envs import terrain as T

FLAT_WORLDS = 8
ROOT = Path(__file__).resolve().parents[1]  # the repository


def standing_qpos(num: int, height: float = robot.STANDING_HEIGHT, x: float = 0.0, y: float = 0.0) -> torch.Tensor:
    q = np.concatenate([[x, y, height, 1, 0, 0, 0], robot.STANDING_POSE])
    return torch.tensor(np.tile(q, (num, 1)), dtype=torch.float32)


@pytest.fixture(scope="session")
def flat_sim() -> BatchedSim:
    return BatchedSim(flat_floor_spec().compile(), FLAT_WORLDS, "cpu")


def reset_standing(sim: BatchedSim) -> None:
    sim.reset_worlds(torch.arange(sim.num_worlds), standing_qpos(sim.num_worlds))
    sim.ctrl[:] = torch.as_tensor(robot.STANDING_POSE, dtype=sim.ctrl.dtype)


def one_pyramid_terrain(rows: list[tuple[int, list[float]]], num_envs: int) -> T.Terrain:
    """Hand-built terrain: ``rows`` of (env, [x, y, z, l, w, h]); slots filled in order per env."""
    pyr = torch.zeros(num_envs, T.MAX_PYRAMIDS, 6)
    mask = torch.zeros(num_envs, T.MAX_PYRAMIDS, dtype=torch.bool)
    used = [0] * num_envs
    for env, params in rows:
        slot = used[env] + (T.SLOTS_PER_LAYER if params[5] < 0 else 0)
        used[env] += 1
        pyr[env, slot] = torch.tensor(params)
        mask[env, slot] = True
    return T.Terrain(pyr, mask, ["custom"] * num_envs)


@pytest.fixture(scope="session")
def ball_spec_factory():
    def make() -> mujoco.MjSpec:
        spec = mujoco.MjSpec()
        spec.option.timestep = 0.005
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        body = spec.worldbody.add_body(name="ball", pos=[0, 0, 0.45])
        body.add_freejoint()
        g = body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02, 0, 0], mass=0.1)
        g.contype, g.conaffinity, g.condim = 1, 0, 6
        g.friction = [2.0, 0.05, 0.05]
        return spec
    return make
