"""A CPU physics backend with the interface of :class:`dexloco.sim.BatchedSim`: MuJoCo C on threads.

Every world is its own compiled MjModel (its own pyramids; all of one size), and
``mujoco.rollout`` steps them all on a persistent thread pool that releases the GIL. The
canonical state is one (N, nstate) float64 array in MuJoCo's ``mjSTATE_FULLPHYSICS`` layout;
``qpos``/``qvel``/``ctrl`` are zero-copy torch views of it. Contact flags and actuator torques
come back from rollout as sensor data: one ``contact`` sensor (count of contacts with the world
body) per robot geom and one ``actuatorfrc`` sensor per motor.

Per-world model fields written by managers (``model_field``) are staged in torch and copied
into the changed worlds' MjModels before the next step.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout

from dexloco import robot
from dexloco.sim import ContactOverflowError, StateViews, diverged

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
_OVERFLOW_WARNINGS = (mujoco.mjtWarning.mjWARN_CONTACTFULL, mujoco.mjtWarning.mjWARN_CNSTRFULL)
_SUPPORTED_FIELDS = {"body_mass", "geom_friction", "geom_solref", "actuator_gainprm", "actuator_biasprm"}
_DEFAULT_LOG_FILE = "MUJOCO_LOG.TXT"


def keep_mujoco_log_out_of_cwd() -> None:
    """Send MuJoCo's warnings to the console only, unless the user has pointed its log file elsewhere.

    An unstable world ("Nan, Inf or huge value in QVEL") is routine in RL: the env resets it and
    counts it in ``Episode/nan_resets``. MuJoCo's default handler also appends each such line to
    MUJOCO_LOG.TXT in whatever folder the script runs from, which litters the user's checkout.
    """
    config = mujoco.MjLogConfig.get()
    if config.logto_file and config.logfile == _DEFAULT_LOG_FILE:
        config.logto_file = False
        config.set()


def add_backend_sensors(spec: mujoco.MjSpec) -> list[str]:
    """Contact-count sensors for each robot geom and torque sensors for each motor; returns the geoms."""
    geoms = [g.name for g in spec.geoms if g.contype == robot.ROBOT_CONTYPE and g.name]
    for name in geoms:
        s = spec.add_sensor(name=f"contact_{name}", type=mujoco.mjtSensor.mjSENS_CONTACT,
                            objtype=mujoco.mjtObj.mjOBJ_GEOM, objname=name,
                            reftype=mujoco.mjtObj.mjOBJ_BODY, refname="world")
        s.intprm[0] = 1  # report "found": the number of matching contacts
        s.intprm[2] = 1
    for act in spec.actuators:
        spec.add_sensor(name=f"torque_{act.name}", type=mujoco.mjtSensor.mjSENS_ACTUATORFRC,
                        objtype=mujoco.mjtObj.mjOBJ_ACTUATOR, objname=act.name)
    return geoms


class MujocoSim(StateViews):
    """N worlds stepped by MuJoCo C threads; see the module docstring. CPU only."""

    def __init__(self, models: list[mujoco.MjModel], decimation: int = 4, nthread: int | None = None,
                 contact_geoms: list[str] | None = None) -> None:
        if not models:
            raise ValueError("MujocoSim needs at least one world")
        if decimation < 1:
            raise ValueError(f"decimation must be >= 1, got {decimation}")
        self.models = models
        self.mj_model = models[0]
        self.num_worlds = len(models)
        self.decimation = decimation
        self.device = torch.device("cpu")
        self.is_cuda = False
        keep_mujoco_log_out_of_cwd()
        m = self.mj_model
        for other in models[1:]:
            if (other.nq, other.nv, other.ngeom, other.nmeshvert, other.nsensordata) != (
                    m.nq, m.nv, m.ngeom, m.nmeshvert, m.nsensordata):
                raise ValueError("all worlds of a MujocoSim must compile to models of one size")
        self.nthread = nthread or max(1, os.cpu_count() or 1)
        self._datas = [mujoco.MjData(m) for _ in range(self.nthread)]
        nstate = mujoco.mj_stateSize(m, _STATE)
        self._state = np.zeros((self.num_worlds, nstate))
        data = mujoco.MjData(m)
        if m.nkey:
            mujoco.mj_resetDataKeyframe(m, data, 0)
        mujoco.mj_forward(m, data)
        mujoco.mj_getState(m, data, self._state[0], _STATE)
        self._state[1:] = self._state[0]
        self._ctrl = np.zeros((self.num_worlds, m.nu))
        self._control = np.zeros((self.num_worlds, decimation, m.nu))
        self._out_state = np.zeros((self.num_worlds, decimation, nstate))
        self._out_sensor = np.zeros((self.num_worlds, decimation, m.nsensordata))
        self._pool = mj_rollout.Rollout(nthread=self.nthread)
        state = torch.from_numpy(self._state)
        self.qpos = state[:, 1:1 + m.nq]
        self.qvel = state[:, 1 + m.nq:1 + m.nq + m.nv]
        self.time = state[:, 0]
        self.ctrl = torch.from_numpy(self._ctrl)
        self.qacc = torch.zeros(self.num_worlds, m.nv, dtype=torch.float64)
        geoms = contact_geoms or []
        self._contact_adr = np.array([m.sensor_adr[m.sensor(f"contact_{g}").id] for g in geoms], dtype=np.int64)
        parts = robot.part_of_geom(m)
        geom_part = np.array([parts[m.geom(g).id] for g in geoms], dtype=np.int64)
        self._geom_to_part = torch.zeros(len(geoms), len(robot.CONTACT_PARTS))
        self._geom_to_part[torch.arange(len(geoms)), torch.from_numpy(geom_part)] = 1.0
        self._torque_adr = np.array([m.sensor_adr[m.sensor(f"torque_{m.actuator(a).name}").id] for a in range(m.nu)],
                                    dtype=np.int64)
        self.actuator_force = torch.zeros(self.num_worlds, m.nu, dtype=torch.float64)
        self._contacts = torch.zeros(self.num_worlds, len(robot.CONTACT_PARTS), dtype=torch.bool)
        self._staged: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        self._bad = torch.zeros(self.num_worlds, dtype=torch.bool)
        self._overflow = False

    def model_field(self, name: str) -> torch.Tensor:
        """A writable (N, ...) staging copy of a per-world model field, applied at the next step."""
        if name not in _SUPPORTED_FIELDS:
            raise KeyError(f"model field {name!r} is not per-world in the MuJoCo backend; "
                           f"available: {', '.join(sorted(_SUPPORTED_FIELDS))}")
        if name not in self._staged:
            values = torch.from_numpy(np.stack([getattr(mm, name) for mm in self.models]).copy())
            self._staged[name] = (values, values.clone())
        return self._staged[name][0]

    def per_world_gravity(self) -> torch.Tensor:
        if "gravity" not in self._staged:
            values = torch.from_numpy(np.stack([mm.opt.gravity for mm in self.models]).copy())
            self._staged["gravity"] = (values, values.clone())
        return self._staged["gravity"][0]

    def _push_staged(self) -> None:
        for name, (values, applied) in self._staged.items():
            changed = (values != applied).reshape(self.num_worlds, -1).any(dim=1).nonzero().flatten().tolist()
            for w in changed:
                target = self.models[w].opt.gravity if name == "gravity" else getattr(self.models[w], name)
                target[...] = values[w].numpy()
            if changed:
                applied[changed] = values[changed]

    # ------------------------------------------------------------------ stepping
    def step(self) -> None:
        self._push_staged()
        # MuJoCo C resets a world whose state goes bad (to its time 0): catch it from both sides
        bad_before = ~np.isfinite(self._state).all(axis=1)
        time_before = self._state[:, 0].copy()
        self._control[:] = self._ctrl[:, None, :]  # targets held over the decimated step
        self._pool.rollout(self.models, self._datas, self._state, self._control, nstep=self.decimation,
                           state=self._out_state, sensordata=self._out_sensor, skip_checks=True)
        self._state[:] = self._out_state[:, -1]
        restarted = self._state[:, 0] < time_before + 0.5 * self.decimation * self.mj_model.opt.timestep
        self._bad |= torch.from_numpy(bad_before | restarted | ~np.isfinite(self._state).all(axis=1))
        last = self._out_sensor[:, -1]
        self.actuator_force.copy_(torch.from_numpy(last[:, self._torque_adr]))
        found = torch.from_numpy(last[:, self._contact_adr] > 0).float()
        self._contacts = (found @ self._geom_to_part) > 0
        for d in self._datas:
            if any(d.warning[w].number for w in _OVERFLOW_WARNINGS):
                self._overflow = True

    def forward(self) -> None:
        """Nothing to recompute: observations read qpos/qvel, contacts come with the next step."""

    def reset_worlds(self, world_ids: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor | None = None) -> None:
        ids = torch.as_tensor(world_ids, dtype=torch.long)
        self.qpos[ids] = qpos.to(self.qpos.dtype)
        self.qvel[ids] = 0.0 if qvel is None else qvel.to(self.qvel.dtype)
        self.ctrl[ids] = 0.0
        self._bad[ids] = False

    def reset_masked(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        m = mask[:, None]
        self.qpos[:] = torch.where(m, qpos.to(self.qpos.dtype), self.qpos)
        self.qvel[:] = torch.where(m, qvel.to(self.qvel.dtype), self.qvel)
        self.ctrl[:] = torch.where(m, torch.zeros_like(self.ctrl), self.ctrl)
        self._bad &= ~mask

    # ------------------------------------------------------------------ health and contacts
    def nan_worlds(self) -> torch.Tensor:
        """Worlds whose state is NaN/Inf/blown up now, or went bad during the last step (MuJoCo reset them)."""
        return self._bad | diverged(self.qpos, self.qvel)

    def overflowed_worlds(self) -> torch.Tensor:
        # MuJoCo C reports a full arena per thread, not per world: all worlds are suspect
        return torch.full((self.num_worlds,), self._overflow, dtype=torch.bool)

    def raise_on_overflow(self) -> None:
        if self._overflow:
            self._overflow = False
            for d in self._datas:
                for w in _OVERFLOW_WARNINGS:
                    d.warning[w].number = 0
            raise ContactOverflowError("MuJoCo's arena ran out of contact/constraint memory in some world; "
                                       "give the scene a larger arena (MjSpec.memory; sim.njmax sizes only the Warp backend)")

    def contact_flags(self) -> torch.Tensor:
        return self._contacts


def build_mujoco_sim(terrain, num_worlds: int | None = None, decimation: int = 4, nthread: int | None = None,
                     base_factory=None) -> MujocoSim:
    """One compiled model per world (world w shows terrain w) and a MujocoSim over them."""
    from envs.tunnel import slotted_world_spec

    num_worlds = terrain.num_envs if num_worlds is None else num_worlds
    if num_worlds > terrain.num_envs:
        raise ValueError(f"{num_worlds} worlds but only {terrain.num_envs} terrains")
    models, geoms = [], None
    for w in range(num_worlds):
        spec = slotted_world_spec(terrain, w, None if base_factory is None else base_factory())
        geoms = add_backend_sensors(spec)
        models.append(spec.compile())
    return MujocoSim(models, decimation=decimation, nthread=nthread, contact_geoms=geoms)
