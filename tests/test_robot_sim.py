"""The Go1 model and the batched MuJoCo-Warp simulation (issue: foundation)."""

from __future__ import annotations

import re
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import torch

from dexloco import robot
from dexloco.sim import BatchedSim, ContactOverflowError, PoolSizes, flat_floor_spec
from tests.conftest import reset_standing, standing_qpos

PART = {name: k for k, name in enumerate(robot.CONTACT_PARTS)}
FEET = [PART[f] for f in robot.FEET]
NON_FEET = [PART[p] for p in robot.COLLISION_PARTS]


def _upright(quat: np.ndarray) -> np.ndarray:
    """z component of the trunk's up axis in the world frame (1 = upright)."""
    x, y = quat[..., 1], quat[..., 2]
    return 1 - 2 * (x * x + y * y)


def test_model_figures():
    m = robot.go1_spec().compile()
    assert m.body_mass.sum() == pytest.approx(12.8, abs=0.2)
    assert m.nu == 12 and m.nq == 19 and m.nv == 18
    for k, name in enumerate(robot.JOINT_NAMES):
        j = m.joint(name)
        kind = name.split("_")[1]
        assert tuple(j.range) == pytest.approx(robot.JOINT_RANGE[kind])
        assert m.dof_armature[j.dofadr[0]] == pytest.approx(robot.ARMATURE[kind])
        act = m.actuator(k)
        assert m.actuator_trnid[k, 0] == j.id
        assert act.gainprm[0] == pytest.approx(20.0)
        assert tuple(act.biasprm[:3]) == pytest.approx((0.0, -20.0, -0.5))
        assert tuple(act.forcerange) == pytest.approx((-robot.TORQUE_LIMIT[kind], robot.TORQUE_LIMIT[kind]))
    assert m.actuator("FR_calf").forcerange[1] == pytest.approx(35.55)
    for leg in robot.LEGS:
        assert m.site(f"{leg}_foot_site").id >= 0
    assert m.site("imu").id >= 0
    assert m.key("stand").qpos[7:] == pytest.approx(robot.STANDING_POSE)
    assert m.opt.timestep == pytest.approx(0.005)
    # thigh of a right leg hangs at y = -0.08 from its hip
    assert tuple(m.body("FR_thigh").pos) == pytest.approx((0, -0.08, 0))


def test_standing_mujoco_c():
    m = flat_floor_spec().compile()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    heights = []
    for _ in range(400):  # 2 s
        mujoco.mj_step(m, d)
        heights.append(d.qpos[2])
    assert 0.22 <= min(heights[100:]) and max(heights) <= 0.36
    assert _upright(d.qpos[3:7]) > 0.99


def test_standing_warp(flat_sim):
    reset_standing(flat_sim)
    heights = []
    for _ in range(100):  # 100 × 4 × 5 ms = 2 s
        flat_sim.step()
        heights.append(flat_sim.trunk_pos[:, 2].clone())
    h = torch.stack(heights[25:])
    assert h.min() >= 0.22 and h.max() <= 0.36
    assert (_upright(flat_sim.trunk_quat.numpy()) > 0.99).all()
    flags = flat_sim.contact_flags()
    assert flags[:, FEET].all(), "every foot stands on the floor"
    assert not flags[:, NON_FEET].any()
    flat_sim.raise_on_overflow()
    assert not flat_sim.nan_worlds().any()


def _run(sim: BatchedSim, steps: int, perturb: int | None) -> torch.Tensor:
    reset_standing(sim)
    if perturb is not None:
        sim.ctrl[perturb] += torch.linspace(-0.3, 0.3, 12)
    traj = []
    for _ in range(steps):
        sim.step()
        traj.append(torch.cat([sim.qpos, sim.qvel], 1).clone())
    return torch.stack(traj, 1)


def test_worlds_are_independent(flat_sim):
    base = _run(flat_sim, 15, None)
    pert = _run(flat_sim, 15, perturb=3)
    others = [w for w in range(flat_sim.num_worlds) if w != 3]
    assert torch.equal(base[others], pert[others]), "unperturbed worlds must be bit-identical"
    assert not torch.allclose(base[3], pert[3])


def test_robot_on_its_back_sets_trunk_flag(flat_sim):
    reset_standing(flat_sim)
    q = standing_qpos(1, height=0.2)
    q[0, 3:7] = torch.tensor([0.0, 1.0, 0.0, 0.0])  # half a turn about x: upside down
    flat_sim.reset_worlds(torch.tensor([5]), q)
    flat_sim.ctrl[5] = torch.as_tensor(robot.STANDING_POSE, dtype=torch.float32)
    for _ in range(40):
        flat_sim.step()
    flags = flat_sim.contact_flags()
    assert flags[5, PART["trunk"]]
    assert not flags[5, FEET].any()
    assert flags[0, FEET].all() and not flags[0, PART["trunk"]]


def test_reset_touches_only_chosen_worlds(flat_sim):
    reset_standing(flat_sim)
    for _ in range(5):
        flat_sim.step()
    before = torch.cat([flat_sim.qpos, flat_sim.qvel, flat_sim.ctrl], 1).clone()
    chosen = torch.tensor([1, 6])
    new_q = standing_qpos(2, height=0.33, x=0.5)
    flat_sim.reset_worlds(chosen, new_q)
    after = torch.cat([flat_sim.qpos, flat_sim.qvel, flat_sim.ctrl], 1)
    rest = [w for w in range(flat_sim.num_worlds) if w not in (1, 6)]
    assert torch.equal(before[rest], after[rest])
    assert torch.allclose(flat_sim.qpos[chosen], new_q)
    assert (flat_sim.qvel[chosen] == 0).all()


def test_nan_is_reported_for_that_world_alone(flat_sim):
    reset_standing(flat_sim)
    flat_sim.qvel[2, 8] = float("nan")
    flat_sim.step()
    nan = flat_sim.nan_worlds()
    assert nan.tolist() == [w == 2 for w in range(flat_sim.num_worlds)]
    flat_sim.reset_worlds(torch.tensor([2]), standing_qpos(1))
    flat_sim.step()
    assert not flat_sim.nan_worlds().any()


def test_contact_pool_overflow_is_raised():
    sim = BatchedSim(flat_floor_spec().compile(), 2, "cpu", pools=PoolSizes(nconmax=1, njmax=256))
    reset_standing(sim)
    for _ in range(10):
        sim.step()
    assert sim.overflowed_worlds().any()
    with pytest.raises(ContactOverflowError, match="nconmax"):
        sim.raise_on_overflow()


def test_bad_arguments_are_rejected():
    m = flat_floor_spec().compile()
    with pytest.raises(ValueError, match="num_worlds"):
        BatchedSim(m, 0)
    with pytest.raises(ValueError, match="device"):
        BatchedSim(m, 1, "tpu")


def test_check_command():
    out = subprocess.run([sys.executable, "-m", "dexloco.sim", "--nworld", "16", "--steps", "200", "--device", "cpu"],
                         capture_output=True, text=True, timeout=600, check=True).stdout.strip().splitlines()[-1]
    m = re.fullmatch(r"physics_steps_per_s=([\d.]+) trunk_height_mean=([\d.]+) nan_worlds=(\d+)", out)
    assert m, out
    assert float(m[1]) > 0
    assert 0.22 <= float(m[2]) <= 0.36
    assert int(m[3]) == 0


@pytest.mark.skipif(torch.cuda.is_available(), reason="Warp's no-driver line is written only where CUDA is missing")
def test_warp_starts_without_a_cuda_warning_on_cpu():
    res = subprocess.run([sys.executable, "-c", "from dexloco.streams import init_warp; init_warp(); init_warp(); "
                          "import warp; print(warp.get_cuda_device_count())"], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0 and res.stdout.strip() == "0", res.stderr[-1500:]
    assert res.stderr == "", res.stderr
