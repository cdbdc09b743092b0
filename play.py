"""Replay a checkpoint: a video, a figure of the terrain with the trunk path, the trajectory.

    python play.py [checkpoint=PATH] [task=confined_hier] [num_envs=1] [level=hard] [seed=0] [steps=N]
                   [device=cpu] [out=DIR] [video=true] [video_size=640x480] [video_every=2] [export=onnx]

``checkpoint`` is a model_<it>.pt or a run directory (its latest model_<it>.pt); without it,
the policy shipped under pretrained/<task>/ (``task`` defaults to confined_hier). The env is
rebuilt from the run config saved in the checkpoint, on an unseen terrain (evaluation seeds),
without observation noise or domain randomisation. Writes to ``out`` (default:
play/<checkpoint name>_<level>_s<seed> beside the checkpoint, under logs/play/<task>/ for a
shipped one; never over an existing folder): ``trajectory.npz``, ``path.png`` and, where
OpenGL is available, ``rollout.gif`` (see dexloco/render.py for MUJOCO_GL): ``video_size`` pixels,
a frame every ``video_every`` policy steps, played back in real time. ``export=onnx`` writes
``policy.onnx`` and ``policy.json`` (observation layout and scales) instead of a rollout.
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"  # must precede the first import of mujoco; see dexloco/render.py

import json
from pathlib import Path

import numpy as np
import torch

from cfg.base import EVAL_SEED_OFFSET
from dexloco import registry, robot
from dexloco.cli import (UsageError, atomic_write_json, check_task, check_writable, eval_env_cfg, load_checkpoint,
                         make_policy, parse_bool, parse_int, parse_kv, parse_size, pick_device, resolve_checkpoint,
                         run_main, shipped_policy, split_overrides)
from dexloco.config import to_dict
from envs import terrain as T
from rewards import terms

OWNED = {"checkpoint", "task", "num_envs", "level", "seed", "steps", "device", "out", "video", "video_size",
         "video_every", "export"}


def fresh_dir(path: Path) -> Path:
    """``path`` if it does not exist yet, else path-1, path-2, …: earlier outputs are kept."""
    out, k = path, 1
    while out.exists():
        out = path.with_name(f"{path.name}-{k}")
        k += 1
    out.mkdir(parents=True)
    return out


def observation_layout(env) -> dict:
    cfg = env.unwrapped.cfg
    o = cfg.observations
    n_scan = len(o.scan_x) * len(o.scan_y)
    c = env.unwrapped.command_manager.num_commands
    parts = [("projected_gravity", 3, 1.0), ("joint_pos_minus_standing", 12, o.joint_pos_scale),
             ("joint_vel", 12, o.joint_vel_scale), ("floor_height_minus_trunk_z", n_scan, o.height_scale),
             ("ceiling_height_minus_trunk_z", n_scan, o.height_scale), (f"command_{cfg.commands.mode}", c, o.command_scale)]
    layout, start = [], 0
    for name, size, scale in parts:
        layout.append({"name": name, "start": start, "size": size, "scale": scale})
        start += size
    return {"observation_dim": start, "groups": layout, "clip": o.clip, "scan_x": list(o.scan_x),
            "scan_y": list(o.scan_y), "action_dim": 12, "action_scale": cfg.action_scale,
            "default_joint_pos": robot.STANDING_POSE.tolist(), "joint_names": list(robot.JOINT_NAMES),
            "policy_hz": 1.0 / env.unwrapped.dt}


def export_onnx(runner, env, out: Path) -> None:
    runner.export_policy_to_onnx(str(out), "policy.onnx")
    atomic_write_json(out / "policy.json", observation_layout(env))
    print(f"wrote {out / 'policy.onnx'} and {out / 'policy.json'}")


def main(argv: list[str]) -> int:
    args = parse_kv(argv)
    own, env_over, _ = split_overrides(args, OWNED)
    level = own.get("level", "hard")
    if level not in T.LEVELS:
        raise UsageError(f"level must be one of {', '.join(T.LEVELS)}, got {level!r}")
    num_envs = parse_int("num_envs", own.get("num_envs", "1"), 1)
    seed = parse_int("seed", own.get("seed", "0"), 0)
    device = pick_device(own.get("device", "cpu"))
    export = own.get("export")
    if export not in (None, "onnx"):
        raise UsageError(f"export supports onnx only, got {export!r}")
    video = parse_bool("video", own.get("video", "true"))
    video_size = parse_size("video_size", own.get("video_size", "640x480"))
    video_every = parse_int("video_every", own.get("video_every", "2"), 1)
    out = Path(own["out"]) if "out" in own else None
    if out is not None:
        check_writable(out, "out", folder=True)
    task = own.get("task")  # the checkpoint last: a bad argument fails before the shipped one is announced
    given = own.get("checkpoint")
    ckpt_path = resolve_checkpoint(given) if given else shipped_policy(task or "confined_hier")
    checkpoint, run = load_checkpoint(ckpt_path)
    if given:  # a shipped policy is of its task by construction
        check_task(ckpt_path, run, [task] if task else [])
    cfg = eval_env_cfg(run.env, {"num_envs": num_envs, "terrain.levels": json.dumps({level: 1.0}),
                                 "terrain.seed": EVAL_SEED_OFFSET + seed, "terrain.file": "", **env_over})
    beside = ckpt_path.parent / "play" if given else Path("logs") / "play" / run.task  # pretrained/ stays as shipped
    if out is None:  # beside the checkpoint: its folder may be one this user cannot write in
        out = beside / f"{ckpt_path.stem}_{level}_s{seed}"
        check_writable(out, "out", folder=True)
    env = registry.make_env(run.task, cfg=cfg, device=device)
    policy, runner = make_policy(env, run, checkpoint, device)
    out = fresh_dir(out)
    if export:
        export_onnx(runner, env, out)
        return 0

    base = env.unwrapped
    steps = parse_int("steps", own.get("steps", str(base.max_episode_length)), 1)
    obs = env.get_observations()
    qpos, local_goal, collisions = [], [], []
    done0, success0 = False, False
    with torch.inference_mode():
        for t in range(steps):
            qpos.append(base.sim.qpos[0].cpu().numpy().copy())
            lp = base.command_manager.local_pose[0].cpu().numpy()
            local_goal.append([lp[0], lp[1], lp[2]])
            obs, _, dones, _ = env.step(policy(obs))
            collisions.append(int(terms.collision(base)[0]))  # the reward's own count
            if dones[0]:
                done0, success0 = True, bool(base.success[0])
                break
            if t % 100 == 0:
                print(f"[play] step {t}/{steps}  trunk x {qpos[-1][0]:+.2f} m", flush=True)
    qpos_arr = np.array(qpos)
    np.savez(out / "trajectory.npz", qpos=qpos_arr, trunk_pos=qpos_arr[:, :3], trunk_quat=qpos_arr[:, 3:7],
             local_goal=np.array(local_goal), goal=base.command_manager.goal_xy[0].cpu().numpy(),
             collisions=np.array(collisions), dt=base.dt, success=success0, finished=done0,
             pyramids=base.terrain.pyramids[0].numpy(), mask=base.terrain.mask[0].numpy(), level=level)
    T.draw(base.terrain, 0, out / "path.png", trunk_path=qpos_arr[:, :3])
    print(f"[play] {'success' if success0 else 'no success'} after {len(qpos) * base.dt:.2f} s, "
          f"{sum(collisions)} collision-steps; wrote {out / 'trajectory.npz'} and {out / 'path.png'}")
    if video:
        from dexloco.render import NoGLError, render_gif
        try:
            n = render_gif(base.terrain, 0, qpos_arr, np.array(local_goal), out / "rollout.gif", every=video_every,
                           frame_s=video_every * base.dt, size=video_size)
            print(f"[play] wrote {out / 'rollout.gif'} ({n} frames)")
        except NoGLError as exc:
            print(f"[play] video skipped: {exc}")
    atomic_write_json(out / "play.json", {"checkpoint": str(ckpt_path), "task": run.task, "level": level, "seed": seed,
                                          "success": success0, "steps": len(qpos), "env": to_dict(cfg)})
    return 0


if __name__ == "__main__":
    run_main(main)
