"""Batched physics over MuJoCo-Warp: N worlds of one model, stepped together on one device.

The simulation owns the Warp model and data and exposes zero-copy torch views of the state the
env reads (``qpos``, ``qvel``, ``ctrl``, ...). ``step()`` runs ``decimation`` physics steps with
the PD targets in ``ctrl`` held; on CUDA those steps are captured once as a CUDA graph and
replayed. Nothing in ``step()`` copies to the host: overflow and NaN checks produce device
tensors, and :meth:`BatchedSim.raise_on_overflow` is the one place that synchronises.

Run ``python -m dexloco.sim --nworld 16 --steps 200 --device cpu`` for a standing check.
"""

from __future__ import annotations

import argparse
import contextlib
import time
from dataclasses import dataclass

import mujoco
import numpy as np
import torch
import warp as wp

# first: it quiets Warp before mujoco_warp initialises it
from dexloco.streams import init_warp, warp_device, warp_stream

import mujoco_warp as mjw  # noqa: E402

from dexloco import robot

# Pool exhaustion corrupts the physics; solver iteration caps only mean an inexact solve.
CAPACITY_OVERFLOWS = (mjw.OverflowType.NEFC | mjw.OverflowType.BROADPHASE | mjw.OverflowType.NARROWPHASE
                      | mjw.OverflowType.NJMAX_NNZ | mjw.OverflowType.CCD | mjw.OverflowType.EPA_HORIZON)


MAX_SPEED = 1e3  # rad/s or m/s: no Go1 joint or trunk gets near it (motor limits ~30 rad/s)


def diverged(qpos: torch.Tensor, qvel: torch.Tensor) -> torch.Tensor:
    """Worlds whose state is NaN/Inf or moves faster than MAX_SPEED: the integration blew up."""
    finite = torch.isfinite(qpos).all(dim=1) & torch.isfinite(qvel).all(dim=1)
    return ~finite | (qvel.abs().amax(dim=1) > MAX_SPEED)


class ContactOverflowError(RuntimeError):
    """A contact or constraint pool of MuJoCo-Warp ran out: the physics of some worlds is wrong."""


@dataclass(frozen=True)
class PoolSizes:
    """Per-world capacity of MuJoCo-Warp's contact and constraint pools.

    The defaults are cfg.base.SimCfg's, sized from measured use (results/pool_usage.json); overflow
    is still detected, never dropped silently.
    """

    nconmax: int = 64
    njmax: int = 256


def torch_device(device: str) -> torch.device:
    """Normalise 'cuda', 'cuda:1' or 'cpu' to a torch device, failing clearly without CUDA."""
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise ValueError(f"unsupported device {device!r}: use 'cpu', 'cuda' or 'cuda:N'") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(f"device {device!r} asked for, but torch sees no CUDA device")
        if dev.index is None:
            dev = torch.device("cuda", torch.cuda.current_device())
    elif dev.type != "cpu":
        raise ValueError(f"unsupported device {device!r}: use 'cpu', 'cuda' or 'cuda:N'")
    return dev


class StateViews:
    """Named slices of ``qpos``/``qvel`` shared by both physics backends (free joint first)."""

    qpos: torch.Tensor
    qvel: torch.Tensor

    @property
    def trunk_pos(self) -> torch.Tensor:
        """World position of the trunk, (N, 3) (a view into qpos)."""
        return self.qpos[:, 0:3]

    @property
    def trunk_quat(self) -> torch.Tensor:
        """Trunk orientation (w, x, y, z), (N, 4)."""
        return self.qpos[:, 3:7]

    @property
    def trunk_lin_vel(self) -> torch.Tensor:
        """Trunk linear velocity in the world frame, (N, 3)."""
        return self.qvel[:, 0:3]

    @property
    def trunk_ang_vel(self) -> torch.Tensor:
        """Trunk angular velocity in the body frame (MuJoCo's free-joint convention), (N, 3)."""
        return self.qvel[:, 3:6]

    @property
    def joint_pos(self) -> torch.Tensor:
        return self.qpos[:, 7:]

    @property
    def joint_vel(self) -> torch.Tensor:
        return self.qvel[:, 6:]


class BatchedSim(StateViews):
    """N independent copies of one MuJoCo model, stepped by MuJoCo-Warp.

    Args:
        mj_model: the compiled scene (robot plus whatever terrain the caller added).
        num_worlds: number of worlds.
        device: 'cpu' (Warp's CPU device, for tests) or 'cuda[:N]'.
        decimation: physics steps per :meth:`step`.
        batched_fields: names of Model fields that get one copy per world (e.g. 'geom_dataid',
            'body_mass'); all others are shared by every world.
        pools: per-world contact and constraint capacities.
    """

    def __init__(self, mj_model: mujoco.MjModel, num_worlds: int, device: str = "cpu", decimation: int = 4,
                 batched_fields: tuple[str, ...] = (), pools: PoolSizes = PoolSizes()) -> None:
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        if decimation < 1:
            raise ValueError(f"decimation must be >= 1, got {decimation}")
        init_warp()
        self.device = torch_device(device)
        self.wp_device = warp_device(self.device)
        self.mj_model = mj_model
        self.num_worlds = num_worlds
        self.decimation = decimation
        self.pools = pools
        with wp.ScopedDevice(self.wp_device):
            self.model = mjw.put_model(mj_model, batch_sizes={name: num_worlds for name in batched_fields})
            # The env reads the flags below; per-step console warnings would flood the log.
            self.model.opt.warn_overflow = 0
            self.data = mjw.make_data(mj_model, nworld=num_worlds, nconmax=pools.nconmax, njmax=pools.njmax)
            if mj_model.nkey > 0:
                mjw.reset_data_keyframe(self.model, self.data, 0)
            mjw.forward(self.model, self.data)
        self._bind_views()
        self._part_of_geom = torch.as_tensor(robot.part_of_geom(mj_model), device=self.device, dtype=torch.long)
        self._terrain_geom = torch.as_tensor(mj_model.geom_bodyid == 0, device=self.device)
        self._graph = None
        self._stream = self._capturable_stream() if self.is_cuda else None
        # let the set-up's launches finish before torch's work, now on the shared stream, begins
        wp.synchronize_device(self.wp_device)

    def _capturable_stream(self) -> "wp.Stream":
        """The one CUDA stream torch and Warp share from here on, made torch's current stream.

        torch starts on the legacy default stream, which CUDA cannot capture into a graph (Warp
        reports it as an "unknown stream"), and torch ≥ 2.12 refuses to capture on blocking
        streams such as Warp's own. A non-blocking torch stream, handed to Warp, serves both: the
        env's tensor ops and the physics stay ordered on one stream with no event or host
        synchronisation between them, and either library can capture it. A non-default stream
        the caller already made current is kept.
        """
        current = torch.cuda.current_stream(self.device)
        if current.cuda_stream == 0:
            current = torch.cuda.Stream(self.device)
            torch.cuda.set_stream(current)
        stream = warp_stream(current)
        # Warp's default stream for the device too: with one stream, entering a Warp scope never
        # makes one stream wait on another, a cross-stream event a capture could not contain
        wp.get_device(self.wp_device).set_stream(stream, sync=True)
        return stream

    # ------------------------------------------------------------------ views
    def _bind_views(self) -> None:
        d = self.data
        view = wp.to_torch
        self.qpos = view(d.qpos)
        self.qvel = view(d.qvel)
        self.qacc = view(d.qacc)
        self.ctrl = view(d.ctrl)
        self.actuator_force = view(d.actuator_force)
        self.sensordata = view(d.sensordata)
        self.xpos = view(d.xpos)
        self.xquat = view(d.xquat)
        self.time = view(d.time)
        self.overflow = view(d.overflow)
        self.nefc = view(d.nefc)
        self.nacon = view(d.nacon)
        self._contact_geom = view(d.contact.geom)
        self._contact_world = view(d.contact.worldid)
        self._contact_dist = view(d.contact.dist)

    def model_field(self, name: str) -> torch.Tensor:
        """Zero-copy torch view of a Model field (shape (num_worlds, ...) when batched)."""
        return wp.to_torch(getattr(self.model, name))

    def data_field(self, name: str) -> torch.Tensor:
        """Zero-copy torch view of a Data field, (num_worlds, ...)."""
        return wp.to_torch(getattr(self.data, name))

    @property
    def is_cuda(self) -> bool:
        return self.device.type == "cuda"

    def sensor(self, name: str) -> torch.Tensor:
        """View of one named sensor's values, (N, dim)."""
        sid = self.mj_model.sensor(name).id
        adr, dim = int(self.mj_model.sensor_adr[sid]), int(self.mj_model.sensor_dim[sid])
        return self.sensordata[:, adr:adr + dim]

    # ------------------------------------------------------------------ stepping
    def _scope(self) -> contextlib.ExitStack:
        """Warp device (and, on CUDA, torch's current stream) for every launch of this sim."""
        stack = contextlib.ExitStack()
        stack.enter_context(wp.ScopedDevice(self.wp_device))
        if self._stream is not None:
            stack.enter_context(wp.ScopedStream(self._stream, sync_enter=False))
        return stack

    def _physics_steps(self) -> None:
        for _ in range(self.decimation):
            mjw.step(self.model, self.data)

    def step(self) -> None:
        """Advance every world by ``decimation`` physics steps with ``ctrl`` held."""
        with self._scope():
            if not self.is_cuda:
                self._physics_steps()
            elif torch.cuda.is_current_stream_capturing():
                # inside a capture of the whole env step (dexloco.cuda_graph): CUDA cannot launch a
                # graph into a capture, so the kernels themselves are recorded, Warp told it is external
                wp.capture_begin(stream=self._stream, external=True, force_module_load=False)
                try:
                    self._physics_steps()
                finally:
                    wp.capture_end(stream=self._stream)
            elif self._graph is None:
                self._physics_steps()  # loads every kernel module before capture
                with wp.ScopedCapture(stream=self._stream) as capture:
                    self._physics_steps()
                self._graph = capture.graph
            else:
                wp.capture_launch(self._graph)

    def forward(self) -> None:
        """Recompute derived quantities (kinematics, contacts, sensors) from qpos/qvel."""
        with self._scope():
            mjw.forward(self.model, self.data)

    def reset_worlds(self, world_ids: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor | None = None) -> None:
        """Put the chosen worlds in the given state; every other world is left untouched.

        Clears their controls, accelerations (the solver warm start) and overflow flags.
        """
        world_ids = torch.as_tensor(world_ids, device=self.device, dtype=torch.long)
        self.qpos[world_ids] = qpos.to(self.qpos.dtype)
        self.qvel[world_ids] = 0.0 if qvel is None else qvel.to(self.qvel.dtype)
        self.qacc[world_ids] = 0.0
        self.overflow[world_ids] = 0
        self.ctrl[world_ids] = 0.0
        wp.to_torch(self.data.qacc_warmstart)[world_ids] = 0.0

    def reset_masked(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        """Like :meth:`reset_worlds` for the worlds where ``mask`` is True, with no host sync.

        ``qpos``/``qvel`` hold a state for every world; only the masked rows are used.
        """
        m = mask.to(self.device)[:, None]
        self.qpos[:] = torch.where(m, qpos.to(self.qpos.dtype), self.qpos)
        self.qvel[:] = torch.where(m, qvel.to(self.qvel.dtype), self.qvel)
        self.qacc[:] = torch.where(m, torch.zeros_like(self.qacc), self.qacc)
        warm = wp.to_torch(self.data.qacc_warmstart)
        warm[:] = torch.where(m, torch.zeros_like(warm), warm)
        self.ctrl[:] = torch.where(m, torch.zeros_like(self.ctrl), self.ctrl)
        self.overflow[:] = torch.where(mask.to(self.device), torch.zeros_like(self.overflow), self.overflow)

    def per_world_gravity(self) -> torch.Tensor:
        """Give every world its own gravity vector and return a writable (N, 3) view of them.

        Must be called before the first :meth:`step` on CUDA: the captured graph holds the array.
        """
        if self._graph is not None:
            raise RuntimeError("per_world_gravity() after the CUDA graph was captured")
        current = self.model.opt.gravity.numpy()
        if current.shape[0] != self.num_worlds:
            with wp.ScopedDevice(self.wp_device):
                self.model.opt.gravity = wp.array(np.tile(current[:1], (self.num_worlds, 1)), dtype=wp.vec3)
            wp.synchronize_device(self.wp_device)
        return wp.to_torch(self.model.opt.gravity)

    # ------------------------------------------------------------------ health
    def nan_worlds(self) -> torch.Tensor:
        """Boolean (N,) of worlds whose state holds NaN, Inf or a blown-up speed (on the device; no sync)."""
        return diverged(self.qpos, self.qvel)

    def overflowed_worlds(self) -> torch.Tensor:
        """Boolean (N,) of worlds whose contact or constraint pools overflowed since the last clear."""
        world_over = (self.overflow & int(CAPACITY_OVERFLOWS)) != 0
        pool_over = self.nacon[0] > self._contact_world.shape[0]
        return world_over | pool_over

    def pool_usage(self) -> dict[str, torch.Tensor]:
        """What the last step used of the pools, as device scalars (no sync): contacts and broadphase
        pairs over all worlds (the pooled ``nconmax × num_worlds``), and the most contacts and
        constraint rows of any one world (``njmax`` bounds the rows of each)."""
        active, world = self._contact_slots()
        per_world = torch.zeros(self.num_worlds, device=self.device, dtype=torch.long)
        per_world.index_add_(0, world, active.long())
        return {"contacts": self.nacon[0].long(), "broadphase_pairs": wp.to_torch(self.data.ncollision)[0].long(),
                "max_contacts_one_world": per_world.max(), "max_rows_one_world": self.nefc.max().long()}

    def raise_on_overflow(self) -> None:
        """Synchronising check: raise with the count if any pool overflowed, then clear the flags."""
        over = self.overflowed_worlds()
        n = int(over.sum())
        if n:
            bits = int(np.bitwise_or.reduce(self.overflow.cpu().numpy()))
            raise ContactOverflowError(
                f"{n} of {self.num_worlds} worlds overflowed MuJoCo-Warp's pools (flags {bits:#x}, nacon "
                f"{int(self.nacon[0])} of {self._contact_world.shape[0]}); raise sim.nconmax / sim.njmax "
                f"(now {self.pools.nconmax} / {self.pools.njmax} per world)")
        self.overflow.zero_()

    # ------------------------------------------------------------------ contacts
    def _contact_slots(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Which slots of the pooled contact arrays hold a contact now, and each slot's world."""
        active = torch.arange(self._contact_world.shape[0], device=self.device) < self.nacon[0]
        return active, self._contact_world.long().clamp(0, self.num_worlds - 1)

    def contact_flags(self) -> torch.Tensor:
        """Boolean (N, len(robot.CONTACT_PARTS)): which robot parts touch the scene now.

        A part touches when one of its geoms has an active contact (penetration ≥ 0) with a
        geom of the world body (floor, ceiling, walls, pyramids). Computed on the device.
        """
        nparts = len(robot.CONTACT_PARTS)
        active, world = self._contact_slots()
        active &= self._contact_dist <= 0.0
        g0, g1 = self._contact_geom[:, 0].long(), self._contact_geom[:, 1].long()
        g0c, g1c = g0.clamp(min=0), g1.clamp(min=0)
        part0, part1 = self._part_of_geom[g0c], self._part_of_geom[g1c]
        terr0, terr1 = self._terrain_geom[g0c], self._terrain_geom[g1c]
        robot_part = torch.where(terr0, part1, part0)
        valid = active & (g0 >= 0) & (g1 >= 0) & (terr0 ^ terr1) & (robot_part >= 0)
        index = world * nparts + robot_part.clamp(min=0)
        counts = torch.zeros(self.num_worlds * nparts, device=self.device, dtype=torch.int32)
        counts.index_add_(0, index, valid.to(torch.int32))
        return counts.view(self.num_worlds, nparts) > 0


def flat_floor_spec() -> mujoco.MjSpec:
    """The Go1 standing on an infinite floor plane at z = 0."""
    spec = robot.go1_spec()
    floor = spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05])
    floor.contype, floor.conaffinity = 0, 1
    return spec


def _main() -> None:
    parser = argparse.ArgumentParser(description="Stand the Go1 on a flat floor in N worlds and time it.")
    parser.add_argument("--nworld", type=int, default=16)
    parser.add_argument("--steps", type=int, default=200, help="physics steps")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--decimation", type=int, default=4)
    args = parser.parse_args()
    if args.nworld < 1 or args.steps < 1:
        parser.error("--nworld and --steps must be positive")
    sim = BatchedSim(flat_floor_spec().compile(), args.nworld, args.device, decimation=args.decimation)
    sim.ctrl[:] = torch.as_tensor(robot.STANDING_POSE, device=sim.device, dtype=sim.ctrl.dtype)
    env_steps = max(1, args.steps // args.decimation)
    sim.step()  # compilation and graph capture are not timed
    _sync(sim.device)
    start = time.perf_counter()
    for _ in range(env_steps):
        sim.step()
    _sync(sim.device)
    elapsed = time.perf_counter() - start
    sim.raise_on_overflow()
    rate = env_steps * args.decimation * args.nworld / elapsed
    print(f"physics_steps_per_s={rate:.1f} trunk_height_mean={sim.trunk_pos[:, 2].mean().item():.4f} "
          f"nan_worlds={int(sim.nan_worlds().sum())}")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    else:
        wp.synchronize()


if __name__ == "__main__":
    _main()
