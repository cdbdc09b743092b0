"""The paper's three approaches as registered tasks."""

from __future__ import annotations

from cfg.base import ConfinedEnvCfg, RewardTermCfg, TrainCfg, default_penalties
from dexloco.registry import register
from envs.confined import ConfinedEnv


def _gait_terms() -> dict[str, RewardTermCfg]:
    """Not in the paper (docs/experiments.md, runs 6-8): without a stepping bonus our policies
    shuffled with all four feet on the ground. Weight 0 gives the paper's reward set back."""
    return {"air_time": RewardTermCfg("feet_air_time", 0.5, scale_by_dt=False)}  # per touchdown (an event)


def _goal_terms() -> dict[str, RewardTermCfg]:
    return {
        "goal": RewardTermCfg("goal_reached", 1.0, scale_by_dt=False),  # +1 per goal reached (an event)
        "stalling": RewardTermCfg("stalling", -1.0, {"min_speed": 0.1}),
        "exploration": RewardTermCfg("exploration", 1.0),
        # not in the paper: the cosine above pays a crawl as much as a walk (runs 5-6)
        "progress": RewardTermCfg("target_speed", 1.0, {"max_speed": 0.5}),
        **_gait_terms(),
        **default_penalties(),
    }


def e2e_env_cfg() -> ConfinedEnvCfg:
    """End-to-end dexterity: the global goal as command, sparse goal reward and goal curriculum."""
    cfg = ConfinedEnvCfg(rewards=_goal_terms())
    cfg.commands.mode = "global"
    cfg.curriculum.enabled = True
    return cfg


def hier_env_cfg() -> ConfinedEnvCfg:
    """Hierarchical dexterity: the planner's local goal as command, the same reward terms."""
    cfg = ConfinedEnvCfg(rewards=_goal_terms())
    cfg.commands.mode = "local"
    return cfg


def _train_cfg_defaults(cfg: TrainCfg) -> TrainCfg:
    # entropy 0.01 let the policy std grow to 2.1 and the deterministic policy stood still (run 4)
    cfg.algorithm.entropy_coef = 0.002
    cfg.init_std = 0.5
    return cfg


def param_env_cfg() -> ConfinedEnvCfg:
    """Parameterised motor skills: track (v_x, v_y, ω_z, h, roll, pitch) derived from the planner."""
    cfg = ConfinedEnvCfg(rewards={
        "track_lin_vel": RewardTermCfg("track_lin_vel", 1.0, {"sigma": 0.25}),
        "track_yaw_rate": RewardTermCfg("track_yaw_rate", 0.5, {"sigma": 0.25}),
        "pose_height": RewardTermCfg("pose_height", -30.0),
        "pose_roll": RewardTermCfg("pose_roll", -1.0),
        "pose_pitch": RewardTermCfg("pose_pitch", -1.0),
        # not in the paper's skill reward: without it the policy stood still for 11 M steps, since
        # standing earns exp(-v_cmd²/σ) = 0.37 of the tracking reward and walking over pyramids
        # costs collisions (docs/experiments.md, run P1); the goal tasks have the same term
        "stalling": RewardTermCfg("stalling", -1.0, {"min_speed": 0.1}),
        # not in the paper either: with tracking and stalling alone the policy still stood or
        # shuffled after 27 M steps (P2-P3); with the goal tasks' capped speed towards the local
        # goal it walked within 10 M (P4)
        "progress": RewardTermCfg("target_speed", 1.0, {"max_speed": 0.5}),
        **_gait_terms(),
        **default_penalties(),
    })
    cfg.commands.mode = "skills"
    return cfg


def _train_cfg(name: str, iterations: int, desired_kl: float | None = None):
    def make() -> TrainCfg:
        cfg = _train_cfg_defaults(TrainCfg(experiment_name=name, max_iterations=iterations))
        if desired_kl is not None:
            cfg.algorithm.desired_kl = desired_kl
        return cfg
    return make


register("confined_e2e", ConfinedEnv, e2e_env_cfg, _train_cfg("confined_e2e", 6000))
# KL target doubled (authors: 0.01): at 0.01 the adaptive schedule held the learning rate low, and
# training success rose later than at 0.02 in 4 of 4 seed pairs on one H200, and on 2 cores in all
# four draws at 0.01 than in any of six at 0.02 (docs/experiments.md, seventy-first to
# seventy-eighth sessions); 0.04 did worse on 2 cores. confined_e2e keeps 0.01: at 0.02 its policy
# std rose towards 1 and its mean actions, which the benchmark takes, learnt little (2 cores, eightieth
# session); from scratch on one H200 at 4096 envs, after 101 M steps, 0.02 had 8 / 1 / 0.5 %
# success against 94 / 81 / 63 % (eighty-first). confined_param keeps 0.01 too: on 2 cores neither
# target walked within 24.6 M steps (eighty-first).
register("confined_hier", ConfinedEnv, hier_env_cfg, _train_cfg("confined_hier", 1500, desired_kl=0.02))
register("confined_param", ConfinedEnv, param_env_cfg, _train_cfg("confined_param", 1500))
