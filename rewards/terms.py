"""Reward terms: pure functions ``term(env, **params) -> Tensor[num_envs]``.

Each returns the unweighted quantity; the weight (its sign included) and whether it is scaled
by the policy period come from the task config (``cfg.rewards``). Terms read only the env's
public state (see :class:`envs.confined.ConfinedEnv`): ``base_lin_vel`` and ``base_ang_vel``
(body frame), ``fell``, ``joint_acc``, ``torques``, ``contacts``, ``actions`` / ``last_actions``,
``target_body_xy`` (where the robot is sent, body frame), ``target_reached``, ``commands``,
``trunk_height``, ``trunk_roll``, ``trunk_pitch``, ``joint_pos``, ``soft_joint_limits`` and the
feet's ``feet_touchdown`` / ``feet_touchdown_air_time``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from dexloco import robot

REWARD_TERMS: dict[str, Callable[..., torch.Tensor]] = {}
_COLLISION_COLUMNS = robot.part_columns(robot.COLLISION_PARTS)


def term(fn: Callable[..., torch.Tensor] | None = None, *, paid_on_divergence: bool = False):
    """Register a reward term under its function name.

    In worlds whose physics diverged (NaN or blown-up state) every term is zeroed, except those
    registered with ``paid_on_divergence`` — the fall penalty, so that breaking the simulation
    never pays better than falling.
    """
    def register(f: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
        f.paid_on_divergence = paid_on_divergence
        REWARD_TERMS[f.__name__] = f
        return f
    return register(fn) if fn is not None else register


@term
def goal_reached(env) -> torch.Tensor:
    """1 at the step the robot comes within reach of its target (global goal, or local goal)."""
    return env.target_reached.float()


@term(paid_on_divergence=True)
def fell(env) -> torch.Tensor:
    """1 at the step the episode ends in a fall (or a diverged simulation); its penalty outweighs
    what ending early would save."""
    return env.fell.float()


@term
def stalling(env, min_speed: float = 0.1) -> torch.Tensor:
    """1 while the planar body speed sqrt(v_x² + v_y²) is below ``min_speed`` (weight −1)."""
    return (env.base_lin_vel[:, :2].norm(dim=1) < min_speed).float()


@term
def exploration(env) -> torch.Tensor:
    """(v_x x_r + v_y y_r) / sqrt((v_x² + v_y²)(x_r² + y_r²)): cosine of velocity and target direction."""
    v = env.base_lin_vel[:, :2]
    r = env.target_body_xy
    return (v * r).sum(1) / (v.norm(dim=1) * r.norm(dim=1)).clamp(min=1e-6)


@term
def target_speed(env, max_speed: float = 0.5) -> torch.Tensor:
    """min(v · r̂, v_max) / v_max: body speed towards the target, capped (not in the paper).

    Unlike ``exploration`` it grows with speed, so walking beats shuffling; the cap keeps
    rushing into obstacles from paying.
    """
    return _speed_towards_target(env).clamp(max=max_speed) / max_speed


def _speed_towards_target(env) -> torch.Tensor:
    """v · r̂: the planar body velocity's component towards the target (m/s)."""
    r = env.target_body_xy
    return (env.base_lin_vel[:, :2] * r).sum(1) / r.norm(dim=1).clamp(min=1e-6)


@term
def feet_air_time(env, min_s: float = 0.1, max_s: float = 0.4, min_target_distance: float = 0.1,
                  min_speed_towards: float | None = None) -> torch.Tensor:
    """Σ_feet clip(t_air − t_min, 0, t_max − t_min) at each touchdown, while the target is farther
    than ``min_target_distance`` and, if ``min_speed_towards`` is set, while the body moves towards
    it at least that fast (m/s) (a stepping bonus after legged_gym's; not in the paper).

    Positive only: a per-touchdown cost for short flights (legged_gym's ``t_air − 0.5``) made
    our policies keep their feet planted rather than step (docs/experiments.md, run 7). The speed
    gate stops paying for stepping in place, which a stalled end-to-end draw earned more of per
    episode than any draw that learnt (docs/experiments.md, eighty-fourth session).
    """
    paid_now = env.target_body_xy.norm(dim=1) > min_target_distance
    if min_speed_towards is not None:
        paid_now &= _speed_towards_target(env) >= min_speed_towards
    paid = (env.feet_touchdown_air_time - min_s).clamp(0.0, max_s - min_s) * env.feet_touchdown
    return paid.sum(1) * paid_now


@term
def joint_acc(env) -> torch.Tensor:
    """‖q̈‖², joint accelerations over one policy step."""
    return env.joint_acc.square().sum(1)


@term
def torque(env) -> torch.Tensor:
    """‖τ‖², actuator torques."""
    return env.torques.square().sum(1)


@term
def collision(env) -> torch.Tensor:
    """N_c: number of trunk, hip, thigh and calf bodies touching the terrain."""
    return env.contacts[:, _COLLISION_COLUMNS].sum(1).float()


@term
def action_rate(env) -> torch.Tensor:
    """‖a − a_prev‖²."""
    return (env.actions - env.last_actions).square().sum(1)


@term
def joint_limit(env) -> torch.Tensor:
    """Σ distance (rad) by which joints pass their soft limits."""
    lo, hi = env.soft_joint_limits[..., 0], env.soft_joint_limits[..., 1]
    q = env.joint_pos
    return ((lo - q).clamp(min=0) + (q - hi).clamp(min=0)).sum(1)


@term
def track_lin_vel(env, sigma: float = 0.25) -> torch.Tensor:
    """exp(−((v_x − v_x^cmd)² + (v_y − v_y^cmd)²) / σ_vxy)."""
    err = (env.base_lin_vel[:, :2] - env.commands[:, :2]).square().sum(1)
    return torch.exp(-err / sigma)


@term
def track_yaw_rate(env, sigma: float = 0.25) -> torch.Tensor:
    """exp(−(ω_z − ω_z^cmd)² / σ_wz)."""
    return torch.exp(-(env.base_ang_vel[:, 2] - env.commands[:, 2]).square() / sigma)


@term
def pose_height(env) -> torch.Tensor:
    """(h_z − h_cmd)², trunk height error."""
    return (env.trunk_height - env.commands[:, 3]).square()


@term
def pose_roll(env) -> torch.Tensor:
    """(θ − θ_cmd)², roll error."""
    return (env.trunk_roll - env.commands[:, 4]).square()


@term
def pose_pitch(env) -> torch.Tensor:
    """(ψ − ψ_cmd)², pitch error."""
    return (env.trunk_pitch - env.commands[:, 5]).square()
