"""The confined terrains: generator statistics, heights against MuJoCo, per-world physics."""

from __future__ import annotations

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import torch
import warp as wp

from dexloco import robot
from envs import terrain as T
from envs import tunnel
from tests.conftest import one_pyramid_terrain, standing_qpos

# ≥ 10 000 pyramids per level
COUNTS = {"easy": 834, "medium": 556, "hard": 417}


@pytest.mark.parametrize("level", T.LEVELS)
def test_generator_statistics(level):
    terrain = T.generate({level: COUNTS[level]}, seed=7)
    n_c = T.LEVEL_COLUMNS[level]
    assert (terrain.mask.sum(1) == 6 * n_c).all()
    assert terrain.mask.sum() >= 10_000
    assert terrain.level == [level] * COUNTS[level]
    p = terrain.pyramids.view(-1, 2, T.N_ROWS, T.MAX_COLUMNS, 6)
    m = terrain.mask.view(-1, 2, T.N_ROWS, T.MAX_COLUMNS)
    dx, dy = 2.5 / T.N_ROWS, 1.5 / n_c
    i = torch.arange(T.N_ROWS).view(1, 1, -1, 1).float()
    j = torch.arange(T.MAX_COLUMNS).view(1, 1, 1, -1).float()
    jitter_x = (p[..., 0] - dx * (i - 1))[m]
    jitter_y = (p[..., 1] - dy * (j - (n_c - 1) / 2))[m]
    for values, lo, hi in ((jitter_x, -0.3, 0.3), (jitter_y, -0.3, 0.3),
                           (p[..., 3][m], 0.2, 0.4), (p[..., 4][m], 0.2, 0.4)):
        assert values.min() >= lo and values.max() <= hi
        assert abs(values.mean().item() - (lo + hi) / 2) < 0.02 * (hi - lo)
    floor, ceil = p[:, 0][m[:, 0]], p[:, 1][m[:, 1]]
    assert (floor[:, 2] == 0).all() and (ceil[:, 2] == 0.5).all()
    assert floor[:, 5].min() >= 0.15 and floor[:, 5].max() <= 0.35
    assert ceil[:, 5].min() >= -0.35 and ceil[:, 5].max() <= -0.15
    assert abs(floor[:, 5].mean().item() - 0.25) < 0.02 * 0.2
    assert abs(ceil[:, 5].mean().item() + 0.25) < 0.02 * 0.2


def test_seeds_reproduce():
    a = T.generate({"easy": 3, "hard": 4}, seed=11)
    b = T.generate({"easy": 3, "hard": 4}, seed=11)
    c = T.generate({"easy": 3, "hard": 4}, seed=12)
    assert torch.equal(a.pyramids, b.pyramids) and torch.equal(a.mask, b.mask)
    assert not torch.equal(a.pyramids, c.pyramids)
    assert a.level == ["easy"] * 3 + ["hard"] * 4


def test_bad_levels_are_rejected():
    with pytest.raises(ValueError, match="unknown level 'extreme'"):
        T.generate({"extreme": 3})
    with pytest.raises(ValueError, match="count"):
        T.generate({"easy": -1})
    with pytest.raises(ValueError, match="shape"):
        T.Terrain(torch.zeros(2, 10, 6), torch.zeros(2, 10, dtype=torch.bool), ["a", "b"])


def test_save_load_round_trip(tmp_path):
    a = T.generate(("medium", 5), seed=3)
    a.save(tmp_path / "t.npz")
    b = T.Terrain.load(tmp_path / "t.npz")
    assert torch.equal(a.pyramids, b.pyramids) and torch.equal(a.mask, b.mask) and a.level == b.level
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read"):
        T.Terrain.load(tmp_path / "bad.npz")


def test_heights_by_hand():
    terrain = one_pyramid_terrain([(0, [0.0, 0.0, 0.0, 0.4, 0.2, 0.3]), (0, [1.0, 0.0, 0.5, 0.2, 0.2, -0.2])], 1)
    pts = torch.tensor([[[0.0, 0.0], [0.1, 0.0], [0.0, 0.05], [0.3, 0.0], [1.0, 0.0], [1.05, 0.0], [0.0, 1.0]]])
    floor = terrain.floor_height(torch.tensor([0]), pts)[0]
    ceil = terrain.ceiling_height(torch.tensor([0]), pts)[0]
    assert floor.tolist() == pytest.approx([0.3, 0.15, 0.15, 0.0, 0.0, 0.0, 0.5])
    assert ceil.tolist() == pytest.approx([0.5, 0.5, 0.5, 0.5, 0.3, 0.4, 0.5])


def test_heights_match_mujoco_ray_casts():
    terrain = T.generate({"hard": 2, "easy": 1}, seed=5)
    gen = np.random.default_rng(0)
    errors = []
    for env in range(terrain.num_envs):
        model = tunnel.single_world_spec(terrain, env, base=mujoco.MjSpec()).compile()
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        xy = np.stack([gen.uniform(-1.4, 1.4, 400), gen.uniform(-0.95, 0.95, 400)], 1)
        q = torch.tensor(xy[None], dtype=torch.float32)
        floor = terrain.floor_height(torch.tensor([env]), q)[0].numpy()
        ceil = terrain.ceiling_height(torch.tensor([env]), q)[0].numpy()
        both = terrain.floor_and_ceiling(torch.tensor([env]), q)
        assert np.array_equal(both[0][0].numpy(), floor) and np.array_equal(both[1][0].numpy(), ceil)
        geomid = np.zeros(1, np.int32)
        for (x, y), f, c in zip(xy, floor, ceil):
            if c - f < 0.004:  # tips meet: no free space to cast through
                continue
            down = mujoco.mj_ray(model, data, np.array([x, y, c - 0.001]), np.array([0, 0, -1.0]), None, 1, -1, geomid)
            up = mujoco.mj_ray(model, data, np.array([x, y, f + 0.001]), np.array([0, 0, 1.0]), None, 1, -1, geomid)
            errors.append(abs((c - 0.001 - down) - f))
            errors.append(abs((f + 0.001 + up) - c))
    assert len(errors) >= 2000
    assert max(errors) < 0.005


def test_height_kernel_answers_as_the_broadcast_formula():
    """The Warp kernel against the torch formula it replaced (the shipped policies trained on
    that one): every point against every slot, masked, largest rise per layer, solid in walls."""
    terrain = T.generate({"easy": 3, "medium": 3, "hard": 4}, seed=2)
    gen = torch.Generator().manual_seed(0)
    ids = torch.randint(0, terrain.num_envs, (40,), generator=gen)  # repeats, any order
    xy = (torch.rand(40, 1, 2, generator=gen) * 2 - 1) * torch.tensor([1.6, 1.1])
    xy = xy + 0.05 * torch.randn(1, 64, 2, generator=gen)  # (40, 64, 2), some points in the walls
    p, m = terrain.pyramids[ids], terrain.mask[ids]
    dx = (xy[:, :, None, 0] - p[:, None, :, 0]).abs() / (0.5 * p[:, None, :, 3])
    dy = (xy[:, :, None, 1] - p[:, None, :, 1]).abs() / (0.5 * p[:, None, :, 4])
    rise = (p[:, None, :, 5].abs() * (1.0 - torch.maximum(dx, dy)).clamp(min=0.0)).masked_fill(~m[:, None], 0.0)
    rise = rise.unflatten(2, (2, T.SLOTS_PER_LAYER)).amax(dim=3)
    wall = xy[..., 1].abs() >= terrain.wall_y
    assert wall.any() and (rise > 0).any()
    floor, ceiling = terrain.floor_and_ceiling(ids, xy.transpose(0, 1).contiguous().transpose(0, 1))  # strided
    assert torch.equal(floor, rise[..., 0].masked_fill(wall, terrain.ceiling_z))
    assert torch.equal(ceiling, (terrain.ceiling_z - rise[..., 1]).masked_fill(wall, terrain.ceiling_z))
    assert terrain.floor_height(ids[:0], xy[:0]).shape == (0, 64)
    with pytest.raises(ValueError, match="xy must be"):
        terrain.floor_height(ids, xy[:, :, :1])
    outside = terrain.floor_and_ceiling(torch.tensor([-1, terrain.num_envs, 0]), xy[:3])
    assert outside[0][:2].isnan().all() and outside[1][:2].isnan().all() and not outside[0][2].isnan().any()


def test_ball_rests_on_pyramid_face(ball_spec_factory):
    terrain = one_pyramid_terrain([(0, [0.2, 0.1, 0.0, 0.8, 0.7, 0.15]),
                                   (1, [-0.3, -0.2, 0.0, 0.7, 0.8, 0.2])], 2)
    sim, _ = tunnel.build_batched_sim(terrain, base=ball_spec_factory())
    xy = torch.tensor([[[0.35, 0.12]], [[-0.32, -0.05]]])
    start = terrain.floor_height(torch.arange(2), xy)[:, 0]
    sim.qpos[:, 0:2] = xy[:, 0]
    sim.qpos[:, 2] = start + 0.05
    sim.qpos[:, 3] = 1.0
    for _ in range(150):
        sim.step()
    assert sim.qvel[:, :3].norm(dim=1).max() < 0.02, "the ball has come to rest"
    rest = sim.qpos[:, :3]
    # the ball touches the face: its centre is one radius from the surface under it
    under = terrain.floor_height(torch.arange(2), rest[:, None, :2])[:, 0]
    assert (rest[:, 2] > under).all() and (rest[:, 2] - under < 0.03).all()
    pos = wp.to_torch(sim.data.contact.pos)[: int(sim.nacon[0])]
    world = sim._contact_world[: int(sim.nacon[0])].long()
    surface = terrain.floor_height(world, pos[:, None, :2])[:, 0]
    assert set(world.tolist()) == {0, 1}
    assert (pos[:, 2] - surface).abs().max() < 0.002
    assert (rest[:, 2] > 0.05).all(), "resting on the pyramid, not the floor"


def test_pyramid_slots_are_per_world():
    # world 0: a floor pyramid right under the robot's trunk; world 1: open floor
    terrain = one_pyramid_terrain([(0, [-1.75, 0.0, 0.0, 0.3, 0.2, 0.33]), (1, [1.0, 0.5, 0.0, 0.3, 0.3, 0.2])], 2)
    sim, slots = tunnel.build_batched_sim(terrain)
    dataid = sim.model_field("geom_dataid")[:, slots.slot_geoms]
    assert (dataid[0] >= 0).sum() == 1 and (dataid[1] >= 0).sum() == 1
    assert dataid[0].max() != dataid[1].max()
    sim.reset_worlds(torch.arange(2), standing_qpos(2, x=-1.75))
    sim.ctrl[:] = torch.as_tensor(robot.STANDING_POSE, dtype=torch.float32)
    for _ in range(25):
        sim.step()
    flags = sim.contact_flags()
    parts = [robot.CONTACT_PARTS.index(p) for p in robot.COLLISION_PARTS]
    assert flags[0, parts].any(), "the robot in world 0 sits on its pyramid"
    assert not flags[1, parts].any()
    assert sim.trunk_pos[0, 2] > sim.trunk_pos[1, 2] + 0.03


def test_full_training_mix_builds():
    terrain = T.generate({"easy": 1000, "medium": 1500, "hard": 1500}, seed=0)
    model = tunnel.batched_spec(terrain).compile()
    assert model.nmesh == 1000 * 12 + 1500 * 18 + 1500 * 24
    slots = tunnel.PyramidSlots(terrain, model)
    assert (slots.dataid >= 0).sum() == model.nmesh


def test_cli_stats_and_pictures(tmp_path):
    out = subprocess.run([sys.executable, "-m", "envs.terrain", "--level", "medium", "--num-envs", "50", "--seed", "0",
                          "--stats"], capture_output=True, text=True, check=True, timeout=120).stdout
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["pyramids_per_env"] == 18 and stats["num_envs"] == 50
    assert 0.2 <= stats["l_floor"]["min"] and stats["l_floor"]["max"] <= 0.4
    img, mesh = tmp_path / "hard.png", tmp_path / "hard.glb"
    subprocess.run([sys.executable, "-m", "envs.terrain", "--level", "hard", "--seed", "0", "--image", str(img),
                    "--mesh", str(mesh)], check=True, timeout=120, capture_output=True)
    assert img.stat().st_size > 10_000 and mesh.stat().st_size > 1_000
    bad = subprocess.run([sys.executable, "-m", "envs.terrain", "--level", "extreme"], capture_output=True, text=True)
    assert bad.returncode != 0 and "invalid choice" in bad.stderr


def test_to_trimesh_has_every_part():
    terrain = T.generate(("easy", 1), seed=0)
    scene = terrain.to_trimesh(0)
    names = set(scene.geometry)
    assert {"floor", "ceiling", "wall+", "wall-"} <= names
    assert sum(n.startswith("pyramid") for n in names) == 12
