"""The Unitree Go1, authored with ``mujoco.MjSpec`` from the figures in ``facts/go1.md``.

Collision primitives only (no visual meshes), PD position actuators (Kp 20, Kd 0.5) with the
motors' torque limits, foot and IMU sites and the standing pose as keyframe ``stand``. Scenes
(terrain, ceiling, walls) are added to the returned spec by :mod:`dexloco.scene`.
"""

from __future__ import annotations

import mujoco
import numpy as np

LEGS = ("FR", "FL", "RR", "RL")
JOINT_KINDS = ("hip", "thigh", "calf")
JOINT_NAMES = tuple(f"{leg}_{kind}_joint" for leg in LEGS for kind in JOINT_KINDS)

KP = 20.0
KD = 0.5
ACTION_SCALE = 0.25
TIMESTEP = 0.005

JOINT_RANGE = {"hip": (-0.863, 0.863), "thigh": (-0.686, 4.501), "calf": (-2.818, -0.888)}
TORQUE_LIMIT = {"hip": 23.7, "thigh": 23.7, "calf": 35.55}
VELOCITY_LIMIT = {"hip": 30.1, "thigh": 30.1, "calf": 20.06}
ARMATURE = {"hip": 0.000111842 * 6**2, "thigh": 0.000111842 * 6**2, "calf": 0.000111842 * 9**2}

_STAND_PER_LEG = {
    "FL": (0.1, 0.8, -1.5),
    "FR": (-0.1, 0.8, -1.5),
    "RL": (0.1, 1.0, -1.5),
    "RR": (-0.1, 1.0, -1.5),
}
STANDING_POSE = np.array([a for leg in LEGS for a in _STAND_PER_LEG[leg]], dtype=np.float64)
STANDING_HEIGHT = 0.30  # trunk height at which resets place the robot; PD sag settles it near 0.26

# Collision bodies, in the order of the contact-flag columns of the simulation.
TRUNK = "trunk"
HIPS = tuple(f"{leg}_hip" for leg in LEGS)
THIGHS = tuple(f"{leg}_thigh" for leg in LEGS)
CALVES = tuple(f"{leg}_calf" for leg in LEGS)
FEET = tuple(f"{leg}_foot" for leg in LEGS)
CONTACT_PARTS = (TRUNK, *HIPS, *THIGHS, *CALVES, *FEET)
COLLISION_PARTS = (TRUNK, *HIPS, *THIGHS, *CALVES)  # contacts of these count as collisions


def part_columns(parts: tuple[str, ...]) -> slice | list[int]:
    """Columns of the (N, len(CONTACT_PARTS)) contact flags that hold ``parts``.

    A slice where the columns are contiguous: indexing with a Python list builds an index tensor
    on the host and copies it to the GPU, which a CUDA graph capture refuses and eager steps pay
    for in every call.
    """
    cols = [CONTACT_PARTS.index(p) for p in parts]
    if cols == list(range(cols[0], cols[0] + len(cols))):
        return slice(cols[0], cols[0] + len(cols))
    return cols


# Robot geoms collide with the scene (contype 1) but not with each other (conaffinity 0).
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 1, 0

_HIP_POS = {"FR": (0.1881, -0.04675, 0), "FL": (0.1881, 0.04675, 0),
            "RR": (-0.1881, -0.04675, 0), "RL": (-0.1881, 0.04675, 0)}

_TRUNK_INERTIAL = dict(mass=5.204, ipos=(0.0223, 0.002, -0.0005),
                       inertia=(0.0716565, 0.0630105, 0.0168101),
                       iquat=(-0.00342088, 0.705204, 0.000106698, 0.708996))
_HIP_IQUAT = {"FR": (0.507341, 0.514169, 0.495027, 0.482891),
              "FL": (0.482891, 0.495027, 0.514169, 0.507341),
              "RR": (0.495027, 0.482891, 0.507341, 0.514169),
              "RL": (0.514169, 0.507341, 0.482891, 0.495027)}
_HIP_IPOS = {"FR": (-0.0049166, 0.00762615, -8.865e-05), "FL": (-0.0049166, -0.00762615, -8.865e-05),
             "RR": (0.0049166, 0.00762615, -8.865e-05), "RL": (0.0049166, -0.00762615, -8.865e-05)}
_HIP_INERTIA = (0.000734064, 0.000468438, 0.000398719)
_THIGH_INERTIA = (0.00478717, 0.00460903, 0.000709268)
_CALF_INERTIAL = dict(mass=0.195862, ipos=(0.00429862, 0.000976676, -0.146197),
                      inertia=(0.00149767, 0.00148468, 3.58427e-05),
                      iquat=(0.691246, 0.00357467, 0.00511118, 0.722592))

FOOT_RADIUS = 0.023
FOOT_OFFSET = -0.213


def _inertial(body: mujoco.MjsBody, mass: float, ipos, inertia, iquat) -> None:
    body.explicitinertial = True
    body.mass = mass
    body.ipos = ipos
    body.inertia = inertia
    body.iquat = iquat


def _capsule(body: mujoco.MjsBody, name: str, radius: float, p0, p1) -> None:
    g = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE)
    g.fromto = np.array([*p0, *p1], dtype=np.float64)
    g.size = [radius, 0, 0]
    _collider(g)


def _collider(geom: mujoco.MjsGeom) -> None:
    geom.contype = ROBOT_CONTYPE
    geom.conaffinity = ROBOT_CONAFFINITY
    geom.condim = 3


def _add_joint(body: mujoco.MjsBody, leg: str, kind: str, axis) -> None:
    j = body.add_joint(name=f"{leg}_{kind}_joint", type=mujoco.mjtJoint.mjJNT_HINGE)
    j.axis = axis
    j.range = JOINT_RANGE[kind]
    j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    j.armature = ARMATURE[kind]


def _add_leg(trunk: mujoco.MjsBody, leg: str) -> None:
    side = -1.0 if leg[1] == "R" else 1.0
    hip = trunk.add_body(name=f"{leg}_hip", pos=_HIP_POS[leg])
    _inertial(hip, 0.68, _HIP_IPOS[leg], _HIP_INERTIA, _HIP_IQUAT[leg])
    _add_joint(hip, leg, "hip", (1, 0, 0))
    _capsule(hip, f"{leg}_hip_collision", 0.05, (0, side * 0.02, 0), (0, side * 0.04, 0))

    thigh = hip.add_body(name=f"{leg}_thigh", pos=(0, side * 0.08, 0))
    thigh_ipos = (-0.00304722, -side * 0.019315, -0.0305004)
    thigh_iquat = ((0.65243, -0.0272313, 0.0775126, 0.753383) if side < 0
                   else (0.753383, 0.0775126, -0.0272313, 0.65243))
    _inertial(thigh, 1.009, thigh_ipos, _THIGH_INERTIA, thigh_iquat)
    _add_joint(thigh, leg, "thigh", (0, 1, 0))
    for k, (p0, p1) in enumerate((((-0.02, 0, 0), (-0.02, 0, -0.16)),
                                  ((0, 0, 0), (-0.02, 0, -0.1)),
                                  ((-0.02, 0, -0.16), (0, 0, -0.2)))):
        _capsule(thigh, f"{leg}_thigh_collision{k}", 0.015, p0, p1)

    calf = thigh.add_body(name=f"{leg}_calf", pos=(0, 0, -0.213))
    _inertial(calf, **_CALF_INERTIAL)
    _add_joint(calf, leg, "calf", (0, 1, 0))
    _capsule(calf, f"{leg}_calf_collision0", 0.01, (0, 0, 0), (0.02, 0, -0.13))
    _capsule(calf, f"{leg}_calf_collision1", 0.01, (0.02, 0, -0.13), (0, 0, -0.2))
    foot = calf.add_geom(name=f"{leg}_foot", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                         size=[FOOT_RADIUS, 0, 0], pos=(0, 0, FOOT_OFFSET))
    _collider(foot)
    foot.friction = [1.0, 0.005, 0.0001]
    calf.add_site(name=f"{leg}_foot_site", pos=(0, 0, FOOT_OFFSET), size=[0.01, 0, 0])


def _add_actuators(spec: mujoco.MjSpec) -> None:
    for name in JOINT_NAMES:
        kind = name.split("_")[1]
        act = spec.add_actuator(name=name.replace("_joint", ""), target=name,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=KP, kv=KD)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        limit = TORQUE_LIMIT[kind]
        act.forcerange = [-limit, limit]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE


def _add_sensors(spec: mujoco.MjSpec) -> None:
    obj = mujoco.mjtObj.mjOBJ_SITE
    for name, kind in (("imu_quat", mujoco.mjtSensor.mjSENS_FRAMEQUAT),
                       ("imu_gyro", mujoco.mjtSensor.mjSENS_GYRO),
                       ("imu_acc", mujoco.mjtSensor.mjSENS_ACCELEROMETER),
                       ("imu_vel", mujoco.mjtSensor.mjSENS_VELOCIMETER)):
        spec.add_sensor(name=name, type=kind, objtype=obj, objname="imu")


def go1_spec(trunk_height: float = STANDING_HEIGHT) -> mujoco.MjSpec:
    """The Go1 alone (no floor), with option settings for 200 Hz physics.

    Solver: Newton with few iterations (walking contacts converge fast); integrator
    implicitfast so that the actuators' Kd term is integrated implicitly.
    """
    spec = mujoco.MjSpec()
    spec.modelname = "go1"
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.iterations = 4
    spec.option.ls_iterations = 8
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.compiler.degree = False

    trunk = spec.worldbody.add_body(name=TRUNK, pos=(0, 0, trunk_height))
    trunk.add_freejoint(name="root")
    _inertial(trunk, **_TRUNK_INERTIAL)
    box = trunk.add_geom(name="trunk_collision", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.13, 0.09, 0.05])
    _collider(box)
    head = trunk.add_geom(name="head_collision", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.06, 0, 0],
                          pos=(0.24, 0, 0))
    _collider(head)
    trunk.add_site(name="imu", pos=(0, 0, 0), size=[0.01, 0, 0])
    for leg in LEGS:
        _add_leg(trunk, leg)
    _add_actuators(spec)
    _add_sensors(spec)
    spec.add_key(name="stand", qpos=np.concatenate([[0, 0, trunk_height, 1, 0, 0, 0], STANDING_POSE]),
                 ctrl=STANDING_POSE.copy())
    return spec


def part_of_geom(model: mujoco.MjModel) -> np.ndarray:
    """Index into CONTACT_PARTS for each geom (-1 for geoms that are not the robot's)."""
    parts = np.full(model.ngeom, -1, dtype=np.int32)
    for g in range(model.ngeom):
        body = model.body(model.geom_bodyid[g]).name
        name = model.geom(g).name
        if name in FEET:
            parts[g] = CONTACT_PARTS.index(name)
        elif body in CONTACT_PARTS:
            parts[g] = CONTACT_PARTS.index(body)
    return parts
