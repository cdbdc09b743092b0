"""The MuJoCo C backend against MuJoCo-Warp (issue: training without a GPU)."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
import torch

from dexloco import registry, robot
from dexloco.config import ConfigError
from dexloco.sim_mujoco import build_mujoco_sim, keep_mujoco_log_out_of_cwd
from envs import tunnel
from tests.conftest import one_pyramid_terrain, standing_qpos

PART = {name: k for k, name in enumerate(robot.CONTACT_PARTS)}
FEET = [PART[f] for f in robot.FEET]
NON_FEET = [PART[p] for p in robot.COLLISION_PARTS]


@pytest.fixture(scope="module")
def both():
    # world 0: open floor; world 1: a tall pyramid under the front-right hip
    terrain = one_pyramid_terrain([(0, [1.0, 0.8, 0.0, 0.2, 0.2, 0.2]),
                                   (1, [-1.75 + 0.19, -0.12, 0.0, 0.4, 0.4, 0.35])], 2)
    warp_sim, _ = tunnel.build_batched_sim(terrain)
    c_sim = build_mujoco_sim(terrain)
    return warp_sim, c_sim


def _start(sims, qpos):
    for sim in sims:
        sim.reset_worlds(torch.arange(2), qpos)


def test_trajectories_agree_within_a_centimetre(both):
    _start(both, standing_qpos(2, x=-1.75))
    worst = 0.0
    for k in range(25):  # 0.5 s: settle, then step in place
        target = robot.STANDING_POSE + (0.25 * np.sin(0.4 * k + np.arange(12)) if k > 5 else 0.0)
        for sim in both:
            sim.ctrl[:] = torch.as_tensor(target, dtype=sim.ctrl.dtype)
            sim.step()
        worst = max(worst, (both[0].trunk_pos[0] - both[1].trunk_pos[0].float()).norm().item())
    assert worst < 0.01
    assert torch.allclose(both[0].actuator_force[0], both[1].actuator_force[0].float(), atol=1.5)


def test_contact_flags_agree_on_its_back(both):
    q = standing_qpos(2, height=0.2, x=-1.75)
    q[:, 3:7] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    _start(both, q)
    for _ in range(30):
        for sim in both:
            sim.ctrl[:] = torch.as_tensor(robot.STANDING_POSE, dtype=sim.ctrl.dtype)
            sim.step()
    for sim in both:
        flags = sim.contact_flags()[0]
        assert flags[PART["trunk"]] and not flags[FEET].any()


def test_contact_flags_agree_against_a_pyramid(both):
    _start(both, standing_qpos(2, x=-1.75))
    for _ in range(10):
        for sim in both:
            sim.ctrl[:] = torch.as_tensor(robot.STANDING_POSE, dtype=sim.ctrl.dtype)
            sim.step()
    warp_flags, c_flags = (sim.contact_flags() for sim in both)
    assert not warp_flags[0, NON_FEET].any() and not c_flags[0, NON_FEET].any()
    assert warp_flags[1, NON_FEET].any(), "the pyramid pushes into the robot"
    assert torch.equal(warp_flags[1, NON_FEET], c_flags[1, NON_FEET])


def test_env_runs_on_mujoco_backend_by_default_on_cpu():
    env = registry.make_env("confined_hier", 4, "cpu")
    assert env.unwrapped.backend == "mujoco"
    obs, rew, done, extras = env.step(torch.zeros(4, 12))
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(rew).all()
    mass = env.unwrapped.sim.model_field("body_mass")[:, env.unwrapped.sim.mj_model.body("trunk").id]
    env.step(torch.zeros(4, 12))
    assert np.allclose([m.body_mass[1] for m in env.unwrapped.sim.models], mass.numpy()), \
        "randomised masses reach the per-world models"


def test_backend_choice_is_checked():
    with pytest.raises(ConfigError, match="'physx' is not a valid value; choose one of 'auto', 'warp', 'mujoco'"):
        registry.make_env("confined_hier", 2, "cpu", **{"sim.backend": "physx"})
    cfg = registry.make_env_cfg("confined_hier", num_envs=2)
    cfg.sim = dataclasses.replace(cfg.sim, backend="physx")  # a config built in code, past the override check
    with pytest.raises(ValueError, match="sim.backend must be one of"):
        registry.make_env("confined_hier", cfg=cfg, device="cpu")


def test_unstable_world_is_flagged_without_a_log_file_in_cwd(both, tmp_path, monkeypatch):
    c_sim = both[1]
    monkeypatch.chdir(tmp_path)
    _start([c_sim], standing_qpos(2, x=-1.75))
    c_sim.qvel[1, 7] = float("inf")
    c_sim.step()
    assert c_sim.nan_worlds().tolist() == [False, True]
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    _start([c_sim], standing_qpos(2, x=-1.75))
    assert not c_sim.nan_worlds().any()


def test_a_log_file_the_user_chose_is_kept(tmp_path):
    before = mujoco.MjLogConfig.get()
    mine = mujoco.MjLogConfig.get()
    mine.logto_file, mine.logfile = True, str(tmp_path / "mine.txt")
    mine.set()
    try:
        keep_mujoco_log_out_of_cwd()
        after = mujoco.MjLogConfig.get()
        assert after.logto_file and after.logfile == str(tmp_path / "mine.txt")
    finally:
        before.set()
