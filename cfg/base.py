"""Config classes shared by every confined-space task.

``ConfinedEnvCfg`` describes the environment (simulation, terrain, observations, commands,
planner, terminations, domain randomisation, curriculum and reward terms); ``TrainCfg`` the
rsl-rl runner (PPO, actor and critic). Tasks in :mod:`cfg.tasks` edit copies of these.
Values marked "authors" come from the paper's public implementation (facts/paper.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal


@dataclass
class SimCfg:
    decimation: int = 4  # policy at 50 Hz over 200 Hz physics
    # Sized from results/pool_usage.json (python -m dexloco.pool_usage, hard terrain): the pooled
    # contacts and broadphase pairs peak at 16.5 per world (policy under ceilings), 3.9× below 64;
    # one world's constraint rows at 73 (robots tumbling among pyramids), 3.5× below 256.
    nconmax: int = 64  # contacts per world, pooled over all worlds (broadphase pairs count too)
    njmax: int = 256  # constraint rows per world, each world on its own
    # warp: MuJoCo-Warp; mujoco: MuJoCo C threads, CPU; auto: warp on CUDA, else mujoco
    backend: Literal["auto", "warp", "mujoco"] = "auto"
    threads: int = 0  # MuJoCo C backend: worker threads (0: one per core)
    cuda_graph: bool = True  # on CUDA (Warp backend): replay the whole env step as one CUDA graph


@dataclass
class TerrainCfg:
    # Relative mix of levels; the paper trains on 1000 easy + 1500 medium + 1500 hard.
    levels: dict[str, float] = field(default_factory=lambda: {"easy": 1000.0, "medium": 1500.0, "hard": 1500.0})
    seed: int = 0  # evaluation terrains use seeds from EVAL_SEED_OFFSET on, never these
    wall_y: float = 1.0
    ceiling_z: float = 0.5
    file: str = ""  # a .npz of your own terrains (envs.terrain.Terrain.save layout); overrides levels


@dataclass
class ObservationCfg:
    scan_x: tuple[float, ...] = tuple(round(0.1 * k, 2) for k in range(1, 11))  # authors
    scan_y: tuple[float, ...] = tuple(round(-0.5 + 0.1 * k, 2) for k in range(11))  # authors
    joint_pos_scale: float = 1.0
    joint_vel_scale: float = 0.05
    height_scale: float = 1.0
    command_scale: float = 1.0
    lin_vel_scale: float = 2.0  # critic only
    ang_vel_scale: float = 0.25  # critic only
    clip: float = 100.0
    noise: bool = True
    gravity_noise: float = 0.05
    joint_pos_noise: float = 0.01
    joint_vel_noise: float = 1.5
    height_noise: float = 0.02


@dataclass
class CommandCfg:
    # global: the final goal (end-to-end); local: the planner's pose (hierarchical);
    # skills: (vx, vy, wz, h, roll, pitch) towards the planner's pose (parameterised skills)
    mode: Literal["global", "local", "skills"] = "local"
    speed: float = 0.5  # m/s, skills mode
    yaw_rate: float = 1.57  # rad/s, skills mode
    yaw_band: float = 0.2  # rad: the yaw-rate command ramps to its maximum over this error


@dataclass
class PlannerCfg:
    x: tuple[float, ...] = (0.5,)  # authors' candidate grid: 1 × 7 × 5 × 3 × 3 × 5 = 1575 poses
    y: tuple[float, ...] = (0.0, 0.15, -0.15, 0.3, -0.3, 0.45, -0.45)
    heights: tuple[float, ...] = (0.23, 0.25, 0.27, 0.29, 0.31)
    roll_deg: tuple[float, ...] = (0.0, 15.0, -15.0)
    pitch_deg: tuple[float, ...] = (0.0, 15.0, -15.0)
    yaw_deg: tuple[float, ...] = (0.0, 22.5, -22.5, 45.0, -45.0)
    torso_size: tuple[float, float, float] = (0.3762, 0.0935, 0.114)  # length, width, height
    footprint_samples: tuple[int, int] = (5, 3)  # points along length, width on the bottom and top faces
    # torso boxes checked on the straight way to each candidate, besides the candidate itself
    # (0: the candidate only, as the paper): see planners/reactive.py
    path_checks: int = 0
    grid_resolution: float = 0.05  # local height grid the candidates read (authors: 5 cm)
    rotation_penalty: float = 0.1  # score per rad of |roll| + |pitch| + |yaw|
    # among poses that differ only in height, the one nearest this wins (the skills task commands
    # it); before, the first listed (0.23 m) won every tie. Its weight is far below any xy step.
    preferred_height: float = 0.27
    replan_period_s: float = 0.2  # each env's planner slot comes round this often
    reach_distance: float = 0.3  # the local goal counts as reached (and is replaced) within this distance (authors)
    max_goal_age_s: float = 1.0  # a local goal not reached by then is replanned anyway
    # nearer than this to the final goal, the local goal is the final goal (0: never, as the paper
    # reads): candidates 0.5 m ahead overshoot a nearer goal. Run 8b's policy scored the same either way.
    goal_capture_distance: float = 0.5
    # goal: candidates laid out along the direction to the final goal, so a robot that has turned
    # away is sent back towards it (with the goal capture above, run 9: 61 % easy on CPU, against
    # 4 % for run 8 at the same budget); body: along the robot's heading, as the paper reads
    frame: Literal["goal", "body"] = "goal"


@dataclass
class TerminationCfg:
    episode_length_s: float = 20.0  # authors
    goal_distance: float = 0.3  # d_g, authors
    min_trunk_height: float = 0.08
    min_up_z: float = 0.0  # the trunk's up axis must keep a positive world z (not upside down)


@dataclass
class ResetCfg:
    start_xy_noise: float = 0.05
    yaw_noise: float = 0.1
    joint_pos_noise: float = 0.05
    trunk_height: float = 0.30


@dataclass
class DomainRandCfg:
    enabled: bool = True
    friction: tuple[float, float] = (0.1, 3.0)  # authors
    restitution: tuple[float, float] = (0.0, 0.4)
    added_trunk_mass: tuple[float, float] = (-1.0, 3.0)  # kg, authors
    motor_strength: tuple[float, float] = (0.9, 1.1)  # authors
    joint_offset: tuple[float, float] = (-0.02, 0.02)  # rad, calibration error per joint
    gravity_scale: tuple[float, float] = (0.95, 1.05)
    gravity_tilt: tuple[float, float] = (0.0, 0.05)  # rad away from vertical


@dataclass
class CurriculumCfg:
    enabled: bool = False
    start_distance: float = 0.6  # goal distance ahead of the start, m (paper: x_g starts at 0.6)
    step: float = 0.2
    success_threshold: float = 0.4
    min_episodes: int = 4  # episodes at a distance before its success rate is judged
    # the rate is over about the last `window` episodes (older ones fade out): with a cumulative
    # count, an env that failed often at a distance stays there long after the policy has learnt it
    window: int = 8


@dataclass
class RewardTermCfg:
    func: str  # a name registered in rewards.terms
    weight: float
    params: dict[str, float | str] = field(default_factory=dict)
    scale_by_dt: bool = True  # rates are per second (legged_gym's convention); events are not


def default_penalties() -> dict[str, RewardTermCfg]:
    return {
        # Stalling alone costs up to 20 per episode: a fall must cost more, or ending early pays.
        "fell": RewardTermCfg("fell", -25.0, scale_by_dt=False),
        "joint_acc": RewardTermCfg("joint_acc", -2.5e-7),  # authors
        "torque": RewardTermCfg("torque", -1e-5),  # authors
        "collision": RewardTermCfg("collision", -5.0),  # authors: per thigh/calf/trunk body per step
        "action_rate": RewardTermCfg("action_rate", -1e-3),  # authors
        "joint_limit": RewardTermCfg("joint_limit", -10.0),  # authors
    }


@dataclass
class ConfinedEnvCfg:
    num_envs: int = 4000
    seed: int = 0
    sim: SimCfg = field(default_factory=SimCfg)
    terrain: TerrainCfg = field(default_factory=TerrainCfg)
    observations: ObservationCfg = field(default_factory=ObservationCfg)
    commands: CommandCfg = field(default_factory=CommandCfg)
    planner: PlannerCfg = field(default_factory=PlannerCfg)
    termination: TerminationCfg = field(default_factory=TerminationCfg)
    reset: ResetCfg = field(default_factory=ResetCfg)
    domain_rand: DomainRandCfg = field(default_factory=DomainRandCfg)
    curriculum: CurriculumCfg = field(default_factory=CurriculumCfg)
    rewards: dict[str, RewardTermCfg] = field(default_factory=default_penalties)
    action_scale: float = 0.25
    action_clip: float = 100.0


@dataclass
class PPOCfg:  # authors' values
    learning_rate: float = 1e-3
    schedule: Literal["adaptive", "fixed"] = "adaptive"  # rsl-rl reads any other word as fixed
    desired_kl: float = 0.01
    gamma: float = 0.99
    lam: float = 0.95
    clip_param: float = 0.2
    entropy_coef: float = 0.01
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    value_loss_coef: float = 1.0
    max_grad_norm: float = 1.0
    use_clipped_value_loss: bool = True


@dataclass
class NetworkCfg:
    hidden_dims: tuple[int, ...] = (512, 256, 128)
    activation: str = "elu"
    obs_normalization: bool = True


@dataclass
class TrainCfg:
    num_steps_per_env: int = 24  # authors
    max_iterations: int = 1500
    save_interval: int = 50
    seed: int = 0
    experiment_name: str = ""
    run_name: str = ""
    init_std: float = 1.0
    # rsl-rl's torch.compile of the actor and critic (not in the paper; off by default): fewer
    # kernel launches in a host-bound update. Its CUDA-graph modes are not offered: rsl-rl
    # rejects them, since a replay overwrites the previous call's outputs.
    torch_compile_mode: Literal["default", "max-autotune-no-cudagraphs"] | None = None
    # the PPO update (dexloco/ppo.py): rsl-rl's own; the same mathematics without host reads,
    # op by op ("eager"); or that with each minibatch and the rollout's policy step replayed as
    # CUDA graphs (op by op on a CPU, where it costs what rsl-rl's does). The graphed one is the
    # default: on an H200 it ran the training loop at 1.45x rsl-rl's (docs/performance.md).
    ppo_update: Literal["rsl_rl", "eager", "cuda_graph"] = "cuda_graph"
    algorithm: PPOCfg = field(default_factory=PPOCfg)
    actor: NetworkCfg = field(default_factory=NetworkCfg)
    critic: NetworkCfg = field(default_factory=NetworkCfg)

    def _algorithm(self) -> dict:
        from dexloco.config import to_dict

        if self.ppo_update == "rsl_rl":
            return {"class_name": "PPO", **to_dict(self.algorithm)}
        return {"class_name": "dexloco.ppo:DevicePPO", "cuda_graph": self.ppo_update == "cuda_graph",
                **to_dict(self.algorithm)}

    def to_rsl_rl(self) -> dict:
        """The dict rsl-rl's OnPolicyRunner takes."""
        from dexloco.config import to_dict

        actor = to_dict(self.actor)
        actor.update(class_name="MLPModel",
                     distribution_cfg={"class_name": "GaussianDistribution", "init_std": self.init_std})
        critic = to_dict(self.critic)
        critic.update(class_name="MLPModel")
        return {
            "num_steps_per_env": self.num_steps_per_env,
            "save_interval": self.save_interval,
            "experiment_name": self.experiment_name,
            "run_name": self.run_name,
            "seed": self.seed,
            "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
            "algorithm": self._algorithm(),
            "actor": actor,
            "critic": critic,
            "logger": "tensorboard",
            "check_for_nan": True,
            "torch_compile_mode": self.torch_compile_mode,
        }


EVAL_SEED_OFFSET = 1_000_003  # evaluation terrain seeds start here; training seeds stay below
DEG = math.pi / 180.0
