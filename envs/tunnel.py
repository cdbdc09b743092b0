"""The tunnel in the physics: floor, ceiling and wall planes plus the pyramids as convex meshes.

Two ways to put a :class:`~envs.terrain.Terrain` into MuJoCo:

* :func:`single_world_spec` — one environment as an ordinary MuJoCo scene (pyramid geoms at
  their places). Used for ray-cast checks, rendering and MuJoCo C.
* :func:`batched_spec` + :class:`PyramidSlots` — one model for all worlds of MuJoCo-Warp. Every
  pyramid of every environment is a mesh asset; the world body has 24 mesh geom *slots* whose
  ``geom_dataid``, ``geom_pos``, ``geom_quat``, ``geom_aabb`` and ``geom_rbound`` are per-world
  model fields. A slot with dataid −1 is absent from that world.

MuJoCo re-centres each mesh on its centroid and turns it onto its principal axes
(``mesh_pos``/``mesh_quat``); a slot's pose is therefore the pyramid's base centre composed with
its own mesh's offset. Geoms of the world body are static in MuJoCo-Warp (their world poses are
computed once when the data is made), so writing a slot also writes ``geom_xpos`` and the
orientation (``geom_xmat`` up to MuJoCo-Warp 4.0, ``geom_xquat`` from 4.1).
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from dexloco import robot
from envs.terrain import MAX_PYRAMIDS, Terrain, pyramid_vertices

# Scene geoms accept the robot's contacts (conaffinity 1) but never start one of their own.
SCENE_CONTYPE, SCENE_CONAFFINITY = 0, 1
SLOT_FIELDS = ("geom_dataid", "geom_pos", "geom_quat", "geom_aabb", "geom_rbound")
_SQRT_HALF = float(np.sqrt(0.5))


def _scene_geom(spec: mujoco.MjSpec, name: str, **kwargs) -> mujoco.MjsGeom:
    g = spec.worldbody.add_geom(name=name, **kwargs)
    g.contype, g.conaffinity = SCENE_CONTYPE, SCENE_CONAFFINITY
    g.condim = 3
    return g


def add_tunnel_shell(spec: mujoco.MjSpec, ceiling_z: float, wall_y: float) -> None:
    """Floor (z = 0, facing up), ceiling (z = ceiling_z, facing down), walls at y = ±wall_y."""
    plane = mujoco.mjtGeom.mjGEOM_PLANE
    _scene_geom(spec, "floor", type=plane, size=[0, 0, 0.05], rgba=[0.55, 0.55, 0.55, 1])
    _scene_geom(spec, "ceiling", type=plane, size=[0, 0, 0.05], pos=[0, 0, ceiling_z], quat=[0, 1, 0, 0],
                rgba=[0.6, 0.6, 0.8, 0.25])
    # a plane's normal is its local z: a quarter turn about x points it along -y or +y
    _scene_geom(spec, "wall_left", type=plane, size=[0, 0, 0.05], pos=[0, wall_y, 0],
                quat=[_SQRT_HALF, _SQRT_HALF, 0, 0], rgba=[0.5, 0.5, 0.5, 0.3])
    _scene_geom(spec, "wall_right", type=plane, size=[0, 0, 0.05], pos=[0, -wall_y, 0],
                quat=[_SQRT_HALF, -_SQRT_HALF, 0, 0], rgba=[0.5, 0.5, 0.5, 0.3])


def _add_pyramid_mesh(spec: mujoco.MjSpec, name: str, params: np.ndarray) -> None:
    mesh = spec.add_mesh(name=name)
    mesh.uservert = pyramid_vertices(params, local=True).astype(np.float32).ravel()


def _rgba(params: np.ndarray) -> list[float]:
    return [0.8, 0.5, 0.25, 1.0] if params[5] > 0 else [0.25, 0.5, 0.8, 1.0]


def single_world_spec(terrain: Terrain, env_id: int, base: mujoco.MjSpec | None = None) -> mujoco.MjSpec:
    """One environment as a plain MuJoCo scene (the Go1 unless ``base`` is given)."""
    spec = robot.go1_spec() if base is None else base
    add_tunnel_shell(spec, terrain.ceiling_z, terrain.wall_y)
    for slot in torch.nonzero(terrain.mask[env_id]).flatten().tolist():
        params = terrain.pyramids[env_id, slot].numpy().astype(np.float64)
        name = f"pyramid{slot}"
        _add_pyramid_mesh(spec, name, params)
        _scene_geom(spec, name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, pos=params[:3], rgba=_rgba(params))
    return spec


# Stand-in for an empty slot in per-world MuJoCo C models, whose sizes must all agree: a small
# pyramid a metre under the floor, where nothing can touch it.
_PARKED = np.array([0.0, 0.0, -1.0, 0.2, 0.2, 0.15])


def slotted_world_spec(terrain: Terrain, env_id: int, base: mujoco.MjSpec | None = None) -> mujoco.MjSpec:
    """One environment with all 24 pyramid slots filled (empty ones parked under the floor).

    Every environment then compiles to a model of the same size, which MuJoCo's rollout needs
    to step many worlds together.
    """
    spec = robot.go1_spec() if base is None else base
    add_tunnel_shell(spec, terrain.ceiling_z, terrain.wall_y)
    for slot in range(MAX_PYRAMIDS):
        present = bool(terrain.mask[env_id, slot])
        params = terrain.pyramids[env_id, slot].numpy().astype(np.float64) if present else _PARKED
        name = slot_geom_name(slot)
        _add_pyramid_mesh(spec, name, params)
        _scene_geom(spec, name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, pos=params[:3], rgba=_rgba(params))
    return spec


def mesh_name(env_id: int, slot: int) -> str:
    return f"pyr_{env_id}_{slot}"


def batched_spec(terrain: Terrain, base: mujoco.MjSpec | None = None) -> mujoco.MjSpec:
    """All environments' pyramids as mesh assets, plus 24 mesh geom slots on the world body."""
    spec = robot.go1_spec() if base is None else base
    add_tunnel_shell(spec, terrain.ceiling_z, terrain.wall_y)
    pyr = terrain.pyramids.numpy().astype(np.float64)
    env_ids, slots = np.nonzero(terrain.mask.numpy())
    for e, s in zip(env_ids.tolist(), slots.tolist()):
        _add_pyramid_mesh(spec, mesh_name(e, s), pyr[e, s])
    first = mesh_name(int(env_ids[0]), int(slots[0]))
    for s in range(MAX_PYRAMIDS):
        # The compiled defaults matter only to worlds that never get assigned; the per-world
        # fields written by PyramidSlots decide what each world really holds.
        _scene_geom(spec, slot_geom_name(s), type=mujoco.mjtGeom.mjGEOM_MESH, meshname=first,
                    rgba=[0.8, 0.5, 0.25, 1.0] if s < MAX_PYRAMIDS // 2 else [0.25, 0.5, 0.8, 1.0])
    return spec


def slot_geom_name(slot: int) -> str:
    return f"pyramid_slot{slot}"


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1)


class PyramidSlots:
    """Per-world values of the 24 pyramid slots, computed from the compiled model.

    ``fields(env_ids)`` gives, for worlds showing environments ``env_ids``, the arrays to write
    into the batched Model fields of :data:`SLOT_FIELDS`; :meth:`apply` writes them into a sim.
    """

    def __init__(self, terrain: Terrain, model: mujoco.MjModel) -> None:
        self.terrain = terrain
        self.slot_geoms = np.array([model.geom(slot_geom_name(s)).id for s in range(MAX_PYRAMIDS)])
        mask = terrain.mask.numpy()
        n_env = terrain.num_envs
        self.dataid = np.full((n_env, MAX_PYRAMIDS), -1, dtype=np.int32)
        env_ids, slots = np.nonzero(mask)
        ids = np.array([model.mesh(mesh_name(e, s)).id for e, s in zip(env_ids.tolist(), slots.tolist())])
        self.dataid[env_ids, slots] = ids
        base = terrain.pyramids.numpy().astype(np.float64)[..., :3]
        # Absent slots keep a harmless pose far below the floor; their dataid is -1 anyway.
        self.pos = np.tile(np.array([0.0, 0.0, -10.0]), (n_env, MAX_PYRAMIDS, 1))
        self.quat = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (n_env, MAX_PYRAMIDS, 1))
        self.aabb = np.zeros((n_env, MAX_PYRAMIDS, 2, 3))
        self.rbound = np.zeros((n_env, MAX_PYRAMIDS))
        self.pos[env_ids, slots] = base[env_ids, slots] + model.mesh_pos[ids]
        self.quat[env_ids, slots] = model.mesh_quat[ids]
        vert_adr = model.mesh_vertadr[ids]
        nvert = model.mesh_vertnum[ids]
        if not (nvert == nvert[0]).all():
            raise RuntimeError("pyramid meshes compiled to different vertex counts")
        verts = model.mesh_vert[vert_adr[:, None] + np.arange(nvert[0])[None, :]]  # (P, 5, 3), mesh frame
        lo, hi = verts.min(axis=1), verts.max(axis=1)
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        self.aabb[env_ids, slots, 0] = centre
        self.aabb[env_ids, slots, 1] = half
        # MuJoCo's bounding radius of a mesh geom encloses its box: |centre| + half, corner-wise
        self.rbound[env_ids, slots] = np.linalg.norm(np.abs(centre) + half, axis=1)

    def apply(self, sim, world_ids: torch.Tensor | None = None, env_ids: torch.Tensor | None = None) -> None:
        """Show environment ``env_ids[k]`` in world ``world_ids[k]`` (default: world w shows env w)."""
        if world_ids is None:
            world_ids = torch.arange(sim.num_worlds)
        if env_ids is None:
            env_ids = world_ids
        world_ids = torch.as_tensor(world_ids, dtype=torch.long)
        env_ids = torch.as_tensor(env_ids, dtype=torch.long)
        if len(world_ids) != len(env_ids):
            raise ValueError("world_ids and env_ids differ in length")
        if len(env_ids) and (env_ids.min() < 0 or env_ids.max() >= self.terrain.num_envs):
            raise IndexError(f"env ids must be in [0, {self.terrain.num_envs})")
        e = env_ids.numpy()
        dev = sim.device
        w = world_ids.to(dev)
        g = torch.as_tensor(self.slot_geoms, device=dev)
        rows, cols = w[:, None], g[None, :]

        def put(name, values):
            field = sim.model_field(name)
            field[rows, cols] = torch.as_tensor(values, device=dev, dtype=field.dtype).view(
                len(e), MAX_PYRAMIDS, *field.shape[2:])

        put("geom_dataid", self.dataid[e])
        put("geom_pos", self.pos[e])
        put("geom_quat", self.quat[e])
        put("geom_aabb", self.aabb[e])
        put("geom_rbound", self.rbound[e])
        xpos = sim.data_field("geom_xpos")
        xpos[rows, cols] = torch.as_tensor(self.pos[e], device=dev, dtype=xpos.dtype)
        if hasattr(sim.data, "geom_xquat"):  # MuJoCo-Warp 4.1 keeps geom frames as quaternions
            xquat = sim.data_field("geom_xquat")
            xquat[rows, cols] = torch.as_tensor(self.quat[e], device=dev, dtype=xquat.dtype)
        else:
            xmat = sim.data_field("geom_xmat")
            xmat[rows, cols] = torch.as_tensor(_quat_to_mat(self.quat[e]), device=dev, dtype=xmat.dtype).view(
                len(e), MAX_PYRAMIDS, 3, 3)


def build_batched_sim(terrain: Terrain, num_worlds: int | None = None, device: str = "cpu",
                      base: mujoco.MjSpec | None = None, extra_batched: tuple[str, ...] = (), **sim_kwargs):
    """Compile the batched tunnel model and a :class:`~dexloco.sim.BatchedSim` with world w showing env w."""
    from dexloco.sim import BatchedSim

    num_worlds = terrain.num_envs if num_worlds is None else num_worlds
    if num_worlds > terrain.num_envs:
        raise ValueError(f"{num_worlds} worlds but only {terrain.num_envs} terrains")
    model = batched_spec(terrain, base).compile()
    sim = BatchedSim(model, num_worlds, device, batched_fields=SLOT_FIELDS + tuple(extra_batched), **sim_kwargs)
    slots = PyramidSlots(terrain, model)
    slots.apply(sim)
    return sim, slots
