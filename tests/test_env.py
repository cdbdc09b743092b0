"""The confined env, its three tasks, managers, registry and configs (issue: env and tasks)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch
import warp as wp
from rsl_rl.runners import OnPolicyRunner

from cfg.base import ConfinedEnvCfg, PlannerCfg, RewardTermCfg, TrainCfg
from cfg.tasks import e2e_env_cfg
from dexloco import registry
from dexloco.config import ConfigError, apply_overrides, from_dict, to_dict
from dexloco.managers import DomainRandomization, GoalCurriculum
from dexloco.rotations import rotate_xy
from envs.observations import scan_points
from envs.terrain import generate
from planners.reactive import ReactivePlanner, candidate_grid
from rewards import terms
from rewards.manager import RewardManager
from tests.conftest import one_pyramid_terrain

TASKS = ("confined_e2e", "confined_hier", "confined_param")
COMMAND_DIMS = {"confined_e2e": 2, "confined_hier": 2, "confined_param": 6}


@pytest.fixture(scope="module")
def hier_env():
    return registry.make_env("confined_hier", 8, "cpu")


@pytest.mark.parametrize("task", TASKS)
def test_runner_learns_two_iterations(task, tmp_path):
    env = registry.make_env(task, 8, "cpu")
    obs = env.get_observations()
    assert obs["policy"].shape == (8, 3 + 12 + 12 + 220 + COMMAND_DIMS[task])
    assert obs["critic"].shape[1] > obs["policy"].shape[1]
    train_cfg = registry.make_train_cfg(task, num_steps_per_env=8)
    runner = OnPolicyRunner(env, train_cfg, log_dir=str(tmp_path), device="cpu")
    runner.learn(2)
    assert runner.current_learning_iteration == 1
    for p in runner.alg.actor.parameters():
        assert torch.isfinite(p).all()
    obs = env.get_observations()
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(obs["critic"]).all()


def test_scandots_match_terrain_heights():
    terrain = one_pyramid_terrain([(0, [-1.2, 0.1, 0.0, 0.4, 0.3, 0.25]), (0, [-1.0, -0.2, 0.5, 0.3, 0.4, -0.2])], 1)
    env = registry.make_env("confined_hier", 1, "cpu", terrain=terrain,
                            **{"observations.noise": False, "domain_rand.enabled": False})
    base = env.unwrapped
    obs = env.get_observations()["policy"][0]
    pts = scan_points(base.cfg.observations)
    yaw = base.trunk_yaw[0]
    c, s = torch.cos(yaw), torch.sin(yaw)
    world = torch.stack([c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1]], 1) + base.trunk_pos[0, :2]
    floor = terrain.floor_height(torch.tensor([0]), world[None])[0]
    ceiling = terrain.ceiling_height(torch.tensor([0]), world[None])[0]
    z = base.trunk_pos[0, 2]
    assert floor.max() > 0.15 and ceiling.min() < 0.4, "the scandots see both pyramids"
    assert torch.allclose(obs[27:137] + z, floor, atol=1e-5)
    assert torch.allclose(obs[137:247] + z, ceiling, atol=1e-5)
    assert torch.allclose(obs[:3], base.projected_gravity[0])


def test_same_seed_same_rollout():
    def rollout():
        env = registry.make_env("confined_hier", 4, "cpu", seed=3)
        gen = torch.Generator().manual_seed(0)
        out = []
        for _ in range(50):
            obs, rew, done, _ = env.step(0.5 * torch.randn(4, 12, generator=gen))
            out.append(torch.cat([obs["policy"], rew[:, None]], 1))
        return torch.stack(out)
    assert torch.equal(rollout(), rollout())


def test_nan_world_is_reset_and_counted(hier_env):
    base = hier_env.unwrapped
    base.sim.qvel[2, 7] = float("nan")
    _, rew, done, extras = hier_env.step(torch.zeros(8, 12))
    assert done[2] and torch.isfinite(rew).all()
    assert extras["log"]["Episode/nan_resets"] >= 1
    assert torch.isfinite(base.sim.qpos).all() and torch.isfinite(base.sim.qvel).all()
    assert base.episode_length_buf[2] == 0


def test_time_out_is_not_a_failure(hier_env):
    base = hier_env.unwrapped
    base.episode_length_buf[:] = base.max_episode_length - 1
    _, _, done, extras = hier_env.step(torch.zeros(8, 12))
    assert done.all() and extras["time_outs"].all()
    assert base.max_episode_length == 1000  # 20 s at 50 Hz


def test_random_episode_ages_are_spread_and_left_out_of_the_statistics(hier_env):
    base = hier_env.unwrapped
    hier_env.step(torch.zeros(8, 12))  # the statistics know their figures after one step
    stats = base.episode_stats
    success = stats.names.index("Episode/success_rate")
    base.randomise_episode_ages()
    ages = base.episode_length_buf.clone()
    assert ((ages >= 0) & (ages < base.max_episode_length)).all() and ages.unique().numel() > 1
    assert base.shortened_episode.all()
    base.episode_length_buf.copy_(torch.tensor([base.max_episode_length - 1] + [0] * 7))
    counted = stats._counts.clone()
    _, _, done, extras = hier_env.step(torch.zeros(8, 12))
    assert done[0] and extras["time_outs"][0] and not done[1:].any()
    assert torch.equal(stats._counts, counted), "a shortened episode's time-out is not the policy's"
    assert base.shortened_episode.tolist() == [False] + [True] * 7, "the next episode is a whole one"
    base.episode_length_buf[0] = base.max_episode_length - 1
    hier_env.step(torch.zeros(8, 12))
    assert stats._counts[success] == counted[success] + 1
    base.shortened_episode.fill_(False)


def test_success_terminates(hier_env):
    base = hier_env.unwrapped
    q = base.sim.qpos.clone()
    q[0, 0:2] = torch.tensor(base.terrain.goal_xy)
    base.sim.qpos[:] = q
    _, rew, done, extras = hier_env.step(torch.zeros(8, 12))
    assert done[0] and not extras["time_outs"][0]
    assert rew[0] > 0.5, "the goal reward is paid"


def test_domain_randomisation_writes_per_world_fields(hier_env):
    base = hier_env.unwrapped
    assert isinstance(hier_env, DomainRandomization)
    mass = base.sim.model_field("body_mass")[:, base.sim.mj_model.body("trunk").id]
    assert mass.unique().numel() == 8
    assert ((mass - 5.204 >= -1.0 - 1e-5) & (mass - 5.204 <= 3.0 + 1e-5)).all()
    friction = base.sim.model_field("geom_friction")[:, 0, 0]
    assert ((friction >= 0.1) & (friction <= 3.0)).all() and friction.unique().numel() == 8
    kp = base.sim.model_field("actuator_gainprm")[:, :, 0]
    assert ((kp >= 18.0 - 1e-4) & (kp <= 22.0 + 1e-4)).all(), "motor strength 0.9-1.1 scales Kp 20"
    g = base.sim.per_world_gravity()
    assert g.shape == (8, 3) and ((g.norm(dim=1) > 9.2) & (g.norm(dim=1) < 10.4)).all()
    assert (base.joint_offset.abs() <= 0.02 + 1e-6).all() and base.joint_offset.abs().sum() > 0


def test_goal_curriculum_rule():
    env = registry.make_env("confined_e2e", 4, "cpu", **{"domain_rand.enabled": False})
    assert isinstance(env, GoalCurriculum)
    assert torch.allclose(env.distance, torch.full((4,), 0.6))
    goal_x = env.unwrapped.command_manager.goal_xy[:, 0]
    assert torch.allclose(goal_x, torch.full((4,), -1.75 + 0.6))
    finished = torch.tensor([True, True, True, False])
    # four episodes of envs 0-2 (env 3 never finishes): 4/4, 2/4 (50 % > 40 %) and 1/4 successes
    per_env = [[True, True, True, True], [True, False, True, False], [False, False, True, False]]
    for episode in range(4):
        env.update(finished, torch.tensor([per_env[e][episode] for e in range(3)] + [False]))
    assert env.distance.tolist() == pytest.approx([0.8, 0.8, 0.6, 0.6])
    assert env.episodes.tolist() == [0, 0, 4, 0], "promotion restarts the statistics"

    # the rate is over the recent episodes: after 40 failures, five successes in a row promote
    # (a cumulative count would need 27)
    lagging = registry.make_env("confined_e2e", 1, "cpu", **{"domain_rand.enabled": False})
    one = torch.tensor([True])
    for _ in range(40):
        lagging.update(one, torch.tensor([False]))
    assert lagging.episodes.item() == pytest.approx(8.0) and lagging.successes.item() == 0.0
    for k in range(5):
        assert lagging.distance.item() == pytest.approx(0.6), f"promoted after {k} successes"
        lagging.update(one, torch.tensor([True]))
    assert lagging.distance.item() == pytest.approx(0.8)
    # an episode that randomise_episode_ages shortened says nothing about the distance
    base = lagging.unwrapped
    base.randomise_episode_ages()
    base.common_step_counter, base.success[:] = 1, True
    lagging._on_reset(base, one)
    assert lagging.episodes.item() == 0.0
    base.shortened_episode.fill_(False)
    lagging._on_reset(base, one)
    assert lagging.episodes.item() == 1.0 and lagging.successes.item() == 1.0
    with pytest.raises(ValueError, match="curriculum.window must be >= curriculum.min_episodes"):
        registry.make_env("confined_e2e", 1, "cpu", **{"curriculum.window": 2})

    # a checkpoint's curriculum continues where it was: same envs as saved, or drawn from it
    state = env.state_dict()
    other = registry.make_env("confined_e2e", 4, "cpu", **{"domain_rand.enabled": False})
    other.load_state_dict(state)
    assert other.distance.tolist() == pytest.approx([0.8, 0.8, 0.6, 0.6]) and other.episodes.tolist() == [0, 0, 4, 0]
    assert torch.allclose(other.unwrapped.command_manager.goal_xy[:, 0], -1.75 + other.distance)
    state["distance"] = torch.tensor([1.4, 2.0])
    other.load_state_dict(state)
    assert all(min(abs(d - 1.4), abs(d - 2.0)) < 1e-6 for d in other.distance.tolist()) and other.episodes.sum() == 0
    assert torch.allclose(other.unwrapped.command_manager.goal_xy[:, 0], -1.75 + other.distance)


def test_planner_open_tunnel_goes_straight():
    terrain = one_pyramid_terrain([(0, [1.5, 0.8, 0.0, 0.2, 0.2, 0.2])], 1)
    planner = ReactivePlanner(PlannerCfg(), terrain, "cpu")
    assert planner.num_candidates == 1575
    pose, valid = planner.plan(torch.tensor([0]), torch.tensor([[-1.0, 0.0]]), torch.tensor([0.0]),
                               torch.tensor([[1.75, 0.0]]))
    assert valid.all()
    assert pose[0, :2].tolist() == pytest.approx([-0.5, 0.0], abs=1e-5)
    assert pose[0, 3:].abs().max() < 1e-6, "no needless tilt or turn"
    assert pose[0, 2] == pytest.approx(0.27), "with every height free, the preferred one"
    # 0.4 m from the goal (closer than the candidates' 0.5 m reach), the goal itself is the target
    pose, _ = planner.plan(torch.tensor([0]), torch.tensor([[1.35, 0.1]]), torch.tensor([0.0]), torch.tensor([[1.75, 0.0]]))
    assert pose[0, :2].tolist() == pytest.approx([1.75, 0.0])
    paper = ReactivePlanner(PlannerCfg(goal_capture_distance=0.0), terrain, "cpu")
    pose, _ = paper.plan(torch.tensor([0]), torch.tensor([[1.35, 0.1]]), torch.tensor([0.0]), torch.tensor([[1.75, 0.0]]))
    assert pose[0, 0] == pytest.approx(1.85, abs=1e-5), "capture off: the 0.5 m candidates overshoot"


def test_planner_avoids_floor_block():
    # a tall floor pyramid right where the straight-ahead pose would stand
    terrain = one_pyramid_terrain([(0, [-0.5, 0.0, 0.0, 0.4, 0.25, 0.35])], 1)
    planner = ReactivePlanner(PlannerCfg(), terrain, "cpu")
    pose, valid = planner.plan(torch.tensor([0]), torch.tensor([[-1.0, 0.0]]), torch.tensor([0.0]),
                               torch.tensor([[1.75, 0.0]]))
    assert valid.all()
    lateral = abs(pose[0, 1].item()) > 0.1
    tilted = pose[0, 3:5].abs().max() > 0.1
    assert lateral or tilted
    pen = planner.validity(torch.tensor([0]), torch.tensor([[-1.0, 0.0]]), torch.tensor([0.0]))
    straight = ((planner.candidates[:, 1] == 0) & (planner.candidates[:, 3:].abs().sum(1) == 0)).nonzero()[:, 0]
    assert (pen[0, straight] > 0).all(), "every untilted straight-ahead pose collides"


def test_planner_lowers_under_low_ceiling():
    # a wide ceiling pyramid whose tip hangs to 0.31 m over the straight-ahead pose
    terrain = one_pyramid_terrain([(0, [-0.5, 0.0, 0.5, 1.6, 2.0, -0.19])], 1)
    planner = ReactivePlanner(PlannerCfg(y=(0.0,), yaw_deg=(0.0,), roll_deg=(0.0,), pitch_deg=(0.0,)), terrain, "cpu")
    pose, valid = planner.plan(torch.tensor([0]), torch.tensor([[-1.0, 0.0]]), torch.tensor([0.0]),
                               torch.tensor([[1.75, 0.0]]))
    assert valid.all()
    assert pose[0, 2] < 0.27, f"height {pose[0, 2]:.3f} should be one of the low poses"
    open_terrain = one_pyramid_terrain([(0, [1.5, 0.8, 0.0, 0.2, 0.2, 0.2])], 1)
    planner2 = ReactivePlanner(planner.cfg, open_terrain, "cpu")
    pen = planner2.validity(torch.tensor([0]), torch.tensor([[-1.0, 0.0]]), torch.tensor([0.0]))
    assert (pen == 0).all()


def test_planner_path_checks_refuse_a_pose_behind_a_low_ceiling():
    """The straight-ahead pose is clear, but a ceiling pyramid hanging to 0.08 m lies on the way to it."""
    terrain = one_pyramid_terrain([(0, [-0.85, 0.0, 0.5, 0.3, 0.3, -0.42])], 1)
    args = (torch.tensor([0]), torch.tensor([[-1.0, 0.0]]), torch.tensor([0.0]), torch.tensor([[1.75, 0.0]]))
    endpoint_only = ReactivePlanner(PlannerCfg(), terrain, "cpu")
    pose, valid = endpoint_only.plan(*args)
    assert valid.all() and pose[0, :2].tolist() == pytest.approx([-0.5, 0.0], abs=1e-5), "the paper's planner goes straight"
    swept = ReactivePlanner(PlannerCfg(path_checks=1), terrain, "cpu")
    pose, valid = swept.plan(*args)
    assert valid.all() and abs(pose[0, 1].item()) > 0.3, f"should go round the pyramid, got y = {pose[0, 1]:.2f}"
    # checking more of the way can only add penetration, never remove it
    rnd = generate({"hard": 4}, seed=5)
    ids, xy, yaw = torch.arange(4), torch.tensor([[-1.0, 0.1], [-0.3, -0.2], [0.2, 0.3], [0.8, 0.0]]), torch.zeros(4)
    before = ReactivePlanner(PlannerCfg(), rnd, "cpu").validity(ids, xy, yaw)
    after = ReactivePlanner(PlannerCfg(path_checks=2), rnd, "cpu").validity(ids, xy, yaw)
    assert (after >= before).all() and (after > before).any()
    with pytest.raises(ValueError, match="planner.path_checks must be >= 0"):
        ReactivePlanner(PlannerCfg(path_checks=-1), rnd, "cpu")


def test_penetration_kernel_answers_as_the_torch_formula():
    """The Warp kernel against the gathers and reductions it replaced (the shipped policies were
    trained with those): bit for bit, for random poses in random terrains."""
    terrain = generate({"easy": 2, "medium": 2, "hard": 2}, seed=3)
    planner = ReactivePlanner(PlannerCfg(), terrain, "cpu")
    gen = torch.Generator().manual_seed(1)
    ids = torch.randint(0, terrain.num_envs, (24,), generator=gen)
    xy = (torch.rand(24, 2, generator=gen) * 2 - 1) * torch.tensor([1.6, 0.9])
    yaw = (torch.rand(24, generator=gen) * 2 - 1) * math.pi
    pen = planner.validity(ids, xy, yaw)
    bottom_idx, bottom_off, top_idx, top_off, shape_start, by_shape, h = (wp.to_torch(a) for a in planner._kernel_tables)
    shape_of = torch.empty(len(by_shape), dtype=torch.long)
    shape_of[by_shape.long()] = torch.repeat_interleave(torch.arange(len(shape_start) - 1), shape_start.diff().long())
    grid = rotate_xy(planner.grid_local.expand(len(ids), -1, -1), yaw) + xy[:, None]
    floor, ceiling = terrain.floor_and_ceiling(ids, grid)
    lowest = (floor[:, bottom_idx] - bottom_off).amax(-1)  # (K, shapes)
    highest = (ceiling[:, top_idx] - top_off).amin(-1)
    expected = (lowest[:, shape_of] - h).clamp(min=0) + (h - highest[:, shape_of]).clamp(min=0)
    assert (expected > 0).any() and (expected == 0).any(), "the poses should include free and blocked ones"
    assert torch.equal(pen, expected)
    assert planner.validity(ids[:0], xy[:0], yaw[:0]).shape == (0, 1575)
    outside = planner.validity(torch.tensor([-1, 0]), xy[:2], yaw[:2])
    assert outside[0].isnan().all() and not outside[1].isnan().any()


def test_candidate_grid_is_the_authors():
    c = candidate_grid(PlannerCfg())
    assert c.shape == (1575, 6)
    assert sorted({round(v, 4) for v in c[:, 1].tolist()}) == [-0.45, -0.3, -0.15, 0.0, 0.15, 0.3, 0.45]
    assert sorted({round(v, 4) for v in c[:, 2].tolist()}) == [0.23, 0.25, 0.27, 0.29, 0.31]
    assert c[:, 5].abs().max() == pytest.approx(math.radians(45))


def _fake_env(**kw):
    n = 2
    base = dict(num_envs=n, device=torch.device("cpu"), base_lin_vel=torch.tensor([[0.3, 0.4, 0.0], [0.05, 0.0, 0.0]]),
                base_ang_vel=torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -0.5]]),
                target_body_xy=torch.tensor([[1.0, 0.0], [0.0, 2.0]]), target_reached=torch.tensor([True, False]), fell=torch.tensor([False, True]),
                joint_acc=torch.full((n, 12), 2.0), torques=torch.full((n, 12), 3.0),
                contacts=torch.zeros(n, 17, dtype=torch.bool), actions=torch.ones(n, 12), last_actions=torch.zeros(n, 12),
                commands=torch.tensor([[0.5, 0.0, 1.0, 0.27, 0.1, -0.1], [0.0, 0.5, 0.0, 0.25, 0.0, 0.0]]),
                trunk_height=torch.tensor([0.30, 0.25]), trunk_roll=torch.tensor([0.0, 0.2]),
                trunk_pitch=torch.tensor([0.0, 0.0]), joint_pos=torch.zeros(n, 12),
                soft_joint_limits=torch.stack([torch.full((n, 12), -1.0), torch.full((n, 12), 1.0)], -1))
    base.update(kw)
    return SimpleNamespace(**base)


def test_reward_terms_by_hand():
    env = _fake_env()
    env.contacts[0, [0, 5, 9, 13]] = True  # trunk, a thigh, a calf, a foot (feet do not count)
    env.joint_pos[1, 0] = 1.3
    approx = pytest.approx
    assert terms.goal_reached(env).tolist() == [1.0, 0.0]
    assert terms.fell(env).tolist() == [0.0, 1.0]
    assert terms.stalling(env, min_speed=0.1).tolist() == [0.0, 1.0]
    assert terms.exploration(env).tolist() == approx([0.6, 0.0])
    assert terms.target_speed(env, max_speed=0.5).tolist() == approx([0.6, 0.0])
    assert terms.target_speed(env, max_speed=0.2).tolist() == approx([1.0, 0.0])  # capped
    # env 0: one foot lands after 0.4 s, another after 0.1 s; env 1 lands too but its target is near
    env.feet_touchdown = torch.tensor([[True, True, False, False], [True, False, False, False]])
    env.feet_touchdown_air_time = torch.tensor([[0.4, 0.1, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0]])
    env.target_body_xy = torch.tensor([[1.0, 0.0], [0.05, 0.0]])
    assert terms.feet_air_time(env, min_s=0.1, max_s=0.4, min_target_distance=0.1).tolist() == approx([0.3, 0.0])
    assert terms.feet_air_time(env, min_s=0.05, max_s=0.3, min_target_distance=0.01).tolist() == approx([0.3, 0.25])
    # gated on speed towards the target: env 0 moves at 0.3 m/s towards x, env 1 at 0.05 m/s
    gated = dict(min_s=0.05, max_s=0.3, min_target_distance=0.01)
    assert terms.feet_air_time(env, **gated, min_speed_towards=0.05).tolist() == approx([0.3, 0.25])
    assert terms.feet_air_time(env, **gated, min_speed_towards=0.1).tolist() == approx([0.3, 0.0])
    assert terms.feet_air_time(env, **gated, min_speed_towards=0.4).tolist() == approx([0.0, 0.0])
    assert terms.joint_acc(env).tolist() == approx([48.0, 48.0])
    assert terms.torque(env).tolist() == approx([108.0, 108.0])
    assert terms.collision(env).tolist() == [3.0, 0.0]
    assert terms.action_rate(env).tolist() == approx([12.0, 12.0])
    assert terms.joint_limit(env).tolist() == approx([0.0, 0.3])
    assert terms.track_lin_vel(env, sigma=0.25).tolist() == approx([math.exp(-(0.04 + 0.16) / 0.25),
                                                                      math.exp(-(0.0025 + 0.25) / 0.25)])
    assert terms.track_yaw_rate(env, sigma=0.25).tolist() == approx([1.0, math.exp(-0.25 / 0.25)])
    assert terms.pose_height(env).tolist() == approx([0.0009, 0.0])
    assert terms.pose_roll(env).tolist() == approx([0.01, 0.04])
    assert terms.pose_pitch(env).tolist() == approx([0.01, 0.0])


def test_reward_config_is_checked_at_build_time():
    with pytest.raises(ValueError, match="unknown term 'colision'"):
        RewardManager({"c": RewardTermCfg("colision", -1.0)}, 2, 0.02, torch.device("cpu"))
    with pytest.raises(ValueError, match="no parameter 'speed'"):
        RewardManager({"s": RewardTermCfg("stalling", -1.0, {"speed": 0.1})}, 2, 0.02, torch.device("cpu"))
    m = RewardManager({"s": RewardTermCfg("stalling", -1.0), "g": RewardTermCfg("goal_reached", 2.0, scale_by_dt=False)},
                      2, 0.02, torch.device("cpu"))
    assert m.compute(_fake_env()).tolist() == pytest.approx([2.0, -0.02])


def test_reward_episode_sums_skip_diverged_worlds():
    m = RewardManager({"s": RewardTermCfg("stalling", -1.0), "g": RewardTermCfg("goal_reached", 2.0, scale_by_dt=False),
                       "f": RewardTermCfg("fell", -10.0, scale_by_dt=False)}, 2, 0.02, torch.device("cpu"))
    env = _fake_env()
    assert m.compute(env).tolist() == pytest.approx([2.0, -10.02])
    # world 1 diverged: only the fall penalty (paid on divergence) counts there
    assert m.compute(env, diverged=torch.tensor([False, True])).tolist() == pytest.approx([2.0, -10.0])
    sums = m.pop_episode_sums(torch.tensor([True, False]))
    assert {k: v.tolist() for k, v in sums.items()} == {"s": pytest.approx([0.0, -0.02]), "g": pytest.approx([4.0, 0.0]),
                                                       "f": pytest.approx([0.0, -20.0])}
    after = m.pop_episode_sums(torch.tensor([False, False]))
    assert after["g"].tolist() == [0.0, 0.0] and after["f"].tolist() == pytest.approx([0.0, -20.0]), "only done worlds restart"


def test_episode_stats_blend_per_figure():
    from envs.confined import EpisodeStats
    stats = EpisodeStats(torch.device("cpu"), horizon=2.0)
    yes, no = torch.tensor([True, True]), torch.tensor([False, False])
    stats.update({"a": torch.tensor([1.0, 3.0]), "b": torch.tensor([5.0, 7.0])}, {"a": yes, "b": no})
    assert {k: float(v) for k, v in stats.values.items()} == {"a": 2.0, "b": 0.0}
    stats.update({"a": torch.tensor([4.0, 9.0]), "b": torch.tensor([5.0, 7.0])},
                 {"a": torch.tensor([True, False]), "b": torch.tensor([False, True])})
    # a: one more episode blends in with weight 1 / (1 + 2); b: its first episode sets it outright
    assert {k: float(v) for k, v in stats.values.items()} == pytest.approx({"a": 2.0 + (4.0 - 2.0) / 3, "b": 7.0})
    with pytest.raises(ValueError, match="episode figures changed"):
        stats.update({"a": torch.ones(2)}, {"a": yes})


def test_config_overrides_are_strict():
    cfg = ConfinedEnvCfg()
    out = apply_overrides(cfg, {"sim.nconmax": "96", "rewards.collision.weight": "-2", "observations.noise": "false",
                                "terrain.levels": '{"hard": 1}', "planner.y": "0,0.2,-0.2"})
    assert out.sim.nconmax == 96 and out.rewards["collision"].weight == -2.0 and out.observations.noise is False
    assert out.terrain.levels == {"hard": 1.0} and out.planner.y == (0.0, 0.2, -0.2)
    assert cfg.sim.nconmax == 64, "the original is untouched"
    with pytest.raises(ConfigError, match=r"unknown config key 'sim.nconmx'.*sim.nconmax"):
        apply_overrides(cfg, {"sim.nconmx": 3})
    with pytest.raises(ConfigError, match="'sim.nconmax'.*not a valid int"):
        apply_overrides(cfg, {"sim.nconmax": "lots"})
    with pytest.raises(ConfigError, match="rewards.colision"):
        apply_overrides(cfg, {"rewards.colision.weight": 1})
    with pytest.raises(ConfigError, match=r"key 'rewards.collision.wieght'; closest valid keys: rewards.collision.weight"):
        apply_overrides(cfg, {"rewards.collision.wieght": 1})  # below a dict entry the error still names the whole key
    with pytest.raises(ConfigError, match=r"key 'train.ppo.lr'; the train config's top-level fields: .*, algorithm, "):
        apply_overrides(TrainCfg(), {"ppo.lr": "1e-3"}, prefix="train.")  # nothing close: what there is instead
    gated = apply_overrides(e2e_env_cfg(), {"rewards.air_time.params.min_speed_towards": "0.1"})  # a term's new parameter
    assert gated.rewards["air_time"].params == {"min_speed_towards": 0.1}
    RewardManager(gated.rewards, 2, 0.02, torch.device("cpu"))  # which the term's signature accepts
    added = apply_overrides(cfg, {"rewards.progress": '{"func": "target_speed", "weight": 1, "params": {"max_speed": 0.4}}'})
    assert added.rewards["progress"].func == "target_speed" and added.rewards["progress"].params == {"max_speed": 0.4}
    with pytest.raises(ConfigError, match="rewards.progress.fnc"):
        apply_overrides(cfg, {"rewards.progress": '{"fnc": "target_speed", "weight": 1}'})
    back = from_dict(ConfinedEnvCfg, to_dict(out))
    assert back == out


def test_train_config_compile_mode_is_checked():
    assert registry.make_train_cfg("confined_hier")["torch_compile_mode"] is None, "off unless asked for"
    assert registry.make_train_cfg("confined_hier", {"torch_compile_mode": "default"})["torch_compile_mode"] == "default"
    with pytest.raises(ConfigError, match="'torch_compile_mode'.*choose one of 'default'"):
        registry.make_train_cfg("confined_hier", {"torch_compile_mode": "reduce-overhead"})  # rsl-rl rejects it late


def test_registry():
    assert set(TASKS) <= set(registry.task_names())
    with pytest.raises(KeyError, match="known tasks: confined_e2e, confined_hier, confined_param"):
        registry.get("confined_hierr")
    train = registry.make_train_cfg("confined_hier")
    assert train["algorithm"]["learning_rate"] == 1e-3 and train["num_steps_per_env"] == 24
    assert train["obs_groups"] == {"actor": ["policy"], "critic": ["critic"]}
    kl = {task: registry.make_train_cfg(task)["algorithm"]["desired_kl"] for task in TASKS}
    assert kl == {"confined_e2e": 0.01, "confined_hier": 0.02, "confined_param": 0.01}, "only hier's was measured"
    assert registry.make_train_cfg("confined_hier", {"algorithm.desired_kl": 0.01})["algorithm"]["desired_kl"] == 0.01
    assert registry.make_env_cfg("confined_e2e").curriculum.enabled
    assert registry.make_env_cfg("confined_param").commands.mode == "skills"


def test_level_mix_follows_weights():
    from envs.confined import level_counts
    assert level_counts({"easy": 1000, "medium": 1500, "hard": 1500}, 4000) == {"easy": 1000, "medium": 1500, "hard": 1500}
    assert sum(level_counts({"easy": 1, "medium": 1.5, "hard": 1.5}, 8).values()) == 8


def test_env_on_warp_backend_learns(tmp_path):
    env = registry.make_env("confined_hier", 8, "cpu", **{"sim.backend": "warp"})
    assert env.unwrapped.backend == "warp"
    runner = OnPolicyRunner(env, registry.make_train_cfg("confined_hier", num_steps_per_env=8), log_dir=None,
                            device="cpu")
    runner.learn(2)
    obs = env.get_observations()
    assert torch.isfinite(obs["policy"]).all()
    env.unwrapped.sim.raise_on_overflow()


def test_local_goals_are_paid_then_replaced():
    env = registry.make_env("confined_hier", 4, "cpu", **{"domain_rand.enabled": False})
    base = env.unwrapped
    cm = base.command_manager
    reached = torch.zeros(4)
    for _ in range(100):  # carry the trunks forward at 0.75 m/s
        base.sim.qpos[:, 0] += 0.015
        _, rew, _, _ = env.step(torch.zeros(4, 12))
        reached += base.target_reached.float()
    assert (reached >= 1).all(), "walking towards the local goals reaches them"
    ahead = cm.local_pose[:, 0] - base.trunk_pos[:, 0]
    assert (ahead > 0).all(), "a reached local goal is replaced by one further on"
    assert (cm.goal_age <= cm.max_age).all()


def test_feet_air_time_counts_flight_and_landing(hier_env):
    base = hier_env.unwrapped
    q = base.sim.qpos.clone()
    q[0, 2] = 0.40  # feet ~0.1 m above the floor, trunk clear of the 0.5 m ceiling
    base.sim.qpos[:] = q
    base.sim.qvel[:] = 0.0
    hier_env.step(torch.zeros(8, 12))
    first = base.feet_air_time[0].clone()
    assert (first > 0).all()
    for _ in range(2):
        hier_env.step(torch.zeros(8, 12))
    assert base.feet_air_time[0].tolist() == pytest.approx((first + 2 * base.dt).tolist())
    landed = torch.zeros(4)
    for _ in range(30):
        hier_env.step(torch.zeros(8, 12))
        landed = torch.maximum(landed, base.feet_touchdown_air_time[0])
    assert (landed >= 3 * base.dt).all(), "every foot's touchdown reports its whole flight"
    assert (base.feet_air_time[0] == 0).any()


@pytest.mark.parametrize("frame, expected_xy", [("body", (-1.30, -0.5)), ("goal", (-1.25, 0.0))])
def test_planner_frame_body_or_goal(frame, expected_xy):
    """A robot turned to face the wall: body-frame candidates (all 0.5 m ahead of it) lead it on
    towards the wall, at best 42° off; goal-frame ones straight down the tunnel."""
    terrain = one_pyramid_terrain([(0, [1.5, 0.8, 0.0, 0.2, 0.2, 0.2])], 1)
    env = registry.make_env("confined_hier", 1, "cpu", terrain=terrain,
                            **{"planner.frame": frame, "reset.start_xy_noise": 0.0, "reset.yaw_noise": 0.0,
                               "domain_rand.enabled": False})
    base = env.unwrapped
    base.sim.qpos[0, 3:7] = torch.tensor([math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4)],
                                         dtype=base.sim.qpos.dtype)  # yaw −90°: facing −y
    base.sim.forward()
    base._update_state()
    base.command_manager.replan_all(base)
    assert base.command_manager.local_pose[0, :2].tolist() == pytest.approx(expected_xy, abs=1e-4)


def test_planner_frame_is_checked():
    with pytest.raises(ConfigError, match="'world' is not a valid value; choose one of 'goal', 'body'"):
        registry.make_env("confined_hier", 1, "cpu", **{"planner.frame": "world"})
    cfg = registry.make_env_cfg("confined_hier", num_envs=1)
    cfg.planner = PlannerCfg(frame="world")  # a config built in code, past the override check
    with pytest.raises(ValueError, match="planner.frame must be one of body, goal"):
        registry.make_env("confined_hier", cfg=cfg, device="cpu")
