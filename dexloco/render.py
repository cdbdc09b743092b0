"""Offscreen rendering of a rollout with MuJoCo's renderer (needs an OpenGL context).

On a GPU host set ``MUJOCO_GL=egl``; on a CPU machine install OSMesa (Debian:
``apt-get install libosmesa6``) and set ``MUJOCO_GL=osmesa``. Without either, :func:`render_gif`
raises :class:`NoGLError` and callers still write their figures and trajectories. MuJoCo reads
``MUJOCO_GL`` when it is first imported, so scripts set it before any other import (play.py
picks ``egl`` when there is no display).
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from envs.terrain import Terrain
from envs.tunnel import single_world_spec


class NoGLError(RuntimeError):
    """No OpenGL context could be made for offscreen rendering."""


def _scene(terrain: Terrain, env_id: int, size: tuple[int, int]) -> mujoco.MjModel:
    spec = single_world_spec(terrain, env_id)
    marker = spec.worldbody.add_body(name="local_goal", mocap=True)
    g = marker.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.04, 0, 0], rgba=[0.1, 0.9, 0.2, 0.9])
    g.contype = g.conaffinity = 0
    goal = spec.worldbody.add_body(name="goal", mocap=True, pos=[*terrain.goal_xy, 0.02])
    g = goal.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.1, 0.01, 0], rgba=[0.9, 0.1, 0.1, 0.8])
    g.contype = g.conaffinity = 0
    spec.visual.global_.offwidth, spec.visual.global_.offheight = size  # the renderer needs a buffer this large
    spec.visual.headlight.ambient = [0.45, 0.45, 0.45]
    spec.visual.headlight.diffuse = [0.7, 0.7, 0.7]
    spec.worldbody.add_light(pos=[0, 0, 0.48], dir=[0, 0, -1], diffuse=[0.6, 0.6, 0.6])
    for geom in spec.geoms:
        if geom.contype == 1:  # the robot's colliders
            geom.rgba = [0.95, 0.75, 0.2, 1.0]
    return spec.compile()


def render_gif(terrain: Terrain, env_id: int, qpos: np.ndarray, local_goal_xyz: np.ndarray, path: Path,
               every: int = 2, frame_s: float = 0.04, size: tuple[int, int] = (640, 480)) -> int:
    """Render every ``every``-th row of ``qpos`` (T, nq), a camera tracking the trunk, into an animated
    GIF showing each frame for ``frame_s`` seconds (``every`` × the policy step plays in real time)."""
    from PIL import Image

    model = _scene(terrain, env_id, size)
    data = mujoco.MjData(model)
    try:
        renderer = mujoco.Renderer(model, height=size[1], width=size[0])
    except Exception as exc:  # the GL backends raise several types
        raise NoGLError(f"no OpenGL context ({type(exc).__name__}: {exc}); set MUJOCO_GL=egl on a GPU host or "
                        "install OSMesa and set MUJOCO_GL=osmesa") from None
    cam = mujoco.MjvCamera()
    cam.distance, cam.elevation, cam.azimuth = 1.1, -8.0, 135.0  # stays under the ceiling
    frames = []
    mocap = model.body("local_goal").mocapid[0]
    for t in range(0, len(qpos), every):
        data.qpos[:] = qpos[t]
        data.mocap_pos[mocap] = local_goal_xyz[t]
        mujoco.mj_forward(model, data)
        cam.lookat[:] = data.qpos[:3]
        renderer.update_scene(data, camera=cam)
        # a flat-shaded scene: 64 colours without dithering look the same and make the file a third smaller
        frames.append(Image.fromarray(renderer.render()).quantize(colors=64, dither=Image.Dither.NONE))
    renderer.close()
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=round(1000 * frame_s), loop=0)
    return len(frames)
