"""The ratchet-screwing scene as an MJCF string built in Python (docs/sim.md).

World frame: z up, metres, the robot's torso faces +x, its right arm is on the -y side.

    robot   the simulated robot of sim/robot.py (7 joints, cameras `head` and `wrist`, site
            `grip`); its wrist camera looks at the bolt head while the handle is held.
    table   top at TABLE_Z (sim/robot.py).
    workpiece  MOCAP body (per-environment pose in d.mocap_pos / d.mocap_quat): a plate with a
            washer.
    wrench  MOCAP body: ratchet ring around the bolt and a handle (site `handle` at
            HANDLE_RADIUS); the task logic sets its yaw = workpiece yaw - wrench_angle (a
            positive angle is clockwise seen from above = tightening).
    bolt    MOCAP body: a hex head (12-vertex convex mesh, 6-fold symmetric); the task logic
            sets its pose (yaw = workpiece yaw - bolt_angle, sunk 0.4 mm per 60 deg).
    end_zone   a flat green box on the table beside the workpiece (visual only).

Collisions are not needed by the task (the grasp is an equality constraint, the bolt is
kinematic), so contacts are disabled globally and every geom has contype = conaffinity = 0:
MJX then runs no collision code at all. Visual-only cylinders are therefore allowed.
Why the wrench is kinematic (no hinge joint, no weld): MJX (3.17) writes d.mocap_pos/quat
into the mocap body *after* the kinematic tree pass, so children of a mocap body do not
follow its per-environment pose (measured: the handle site stayed at the nominal pose). A
hinge under the workpiece therefore cannot work in MJX; the grasp is kinematic instead: while
grasped, the wrench angle follows the grip site's angle about the bolt axis (env.py).
The only physical DoFs are the 7 actuated joints (nq = nv = 7), which also keeps MJX fast.
"""

from __future__ import annotations

import math

import numpy as np

from cfgdp_jax.sim import robot
from cfgdp_jax.sim.robot import HAND_CLOSED, HAND_OPEN, HOME_QPOS, TABLE_Z  # noqa: F401 (the task's names too)

# ---- the task's geometry (metres, radians) ---------------------------------------------------
WORKPIECE_NOMINAL = (0.36, -0.10)  # workpiece (bolt axis) x, y at zero offset
WORKPIECE_Z = TABLE_Z  # workpiece frame origin: on the table top, on the bolt axis
PLATE_HALF = (0.09, 0.09, 0.01)
HANDLE_Z = 0.03  # handle centre height above the workpiece frame origin
HANDLE_RADIUS = 0.14  # bolt axis -> handle grip site
HANDLE_PHI0 = -math.pi / 2  # handle direction (workpiece frame) at wrench angle 0
HEX_FLAT = 0.040  # hex head across flats
HEX_Z = (0.020, 0.065)  # hex head bottom / top above the workpiece frame origin
SINK_PER_RAD = 0.0004 / (math.pi / 3)  # bolt sinks 0.4 mm per 60 deg of tightening
END_ZONE_CENTER = (0.33, -0.44)  # x, y on the table
END_ZONE_HALF = (0.07, 0.05, 0.08)  # half extents; z spans [TABLE_Z, TABLE_Z + 2 * half_z]

MOCAP_WORKPIECE = 0  # index into d.mocap_pos / d.mocap_quat (mocap bodies in MJCF order)
MOCAP_WRENCH = 1
MOCAP_BOLT = 2


def hex_vertices(flat: float = HEX_FLAT, z0: float = HEX_Z[0], z1: float = HEX_Z[1]) -> np.ndarray:
    """12 vertices [12, 3] of a regular hexagonal prism (corners at 0, 60, ... deg)."""
    a = flat / math.sqrt(3.0)  # circumradius
    ang = np.arange(6) * (math.pi / 3)
    ring = np.stack([a * np.cos(ang), a * np.sin(ang)], 1)
    return np.concatenate([np.c_[ring, np.full(6, z0)], np.c_[ring, np.full(6, z1)]], 0)


def build_mjcf(sim_cfg) -> str:
    """The task's MJCF: the robot (sim/robot.py) at the table, the workpiece, wrench, bolt and
    end-zone."""
    hexv = robot.fmt(hex_vertices().ravel())
    # the wrist camera looks at the bolt head's top centre while the handle is grasped
    wrist_target = (robot.L_HAND - (HEX_Z[1] - HANDLE_Z) + 0.01, 0.0, HANDLE_RADIUS)
    phi = HANDLE_PHI0
    hdir = (math.cos(phi), math.sin(phi))
    hr0, hr1 = 0.030, 0.21  # handle box from / to (radius)
    hmid = 0.5 * (hr0 + hr1)
    handle_pos = (hmid * hdir[0], hmid * hdir[1], HANDLE_Z)
    handle_site = (HANDLE_RADIUS * hdir[0], HANDLE_RADIUS * hdir[1], HANDLE_Z)
    handle_euler = f"0 0 {phi:.6g}"
    ez = END_ZONE_CENTER
    f = robot.fmt
    return f"""<mujoco model="cfgdp_screw">
{robot.compiler_xml()}{robot.option_xml(sim_cfg)}{robot.visual_xml(sim_cfg)}  <asset>
    <mesh name="hex" vertex="{hexv}"/>
{robot.ROBOT_MATERIALS}    <material name="steel" rgba="0.85 0.85 0.80 1" specular="0.2" reflectance="0"/>
    <material name="wrench" rgba="0.15 0.25 0.65 1" reflectance="0"/>
    <material name="plate" rgba="0.45 0.45 0.48 1" reflectance="0"/>
    <material name="zone" rgba="0.2 0.75 0.3 1" reflectance="0"/>
{robot.FLOOR_MATERIAL}  </asset>
{robot.default_xml()}  <worldbody>
{robot.LIGHTS_XML}{robot.table_xml()}    <geom name="end_zone" type="box" pos="{ez[0]} {ez[1]} {TABLE_Z + 0.001:.6g}" size="{END_ZONE_HALF[0]} {END_ZONE_HALF[1]} 0.001" material="zone"/>
{robot.TORSO_XML}{robot.head_camera_xml()}{robot.arm_xml(wrist_target)}    <body name="workpiece" mocap="true" pos="{WORKPIECE_NOMINAL[0]} {WORKPIECE_NOMINAL[1]} {WORKPIECE_Z}">
      <geom name="plate" type="box" pos="0 0 {PLATE_HALF[2]}" size="{f(PLATE_HALF)}" material="plate"/>
      <geom name="washer" type="cylinder" pos="0 0 0.021" size="0.026 0.001" material="steel"/>
    </body>
    <body name="wrench" mocap="true" pos="{WORKPIECE_NOMINAL[0]} {WORKPIECE_NOMINAL[1]} {WORKPIECE_Z}">
      <inertial pos="{handle_pos[0]:.6g} {handle_pos[1]:.6g} {HANDLE_Z}" mass="0.3" diaginertia="0.0002 0.002 0.002"/>
      <geom name="wrench_ring" type="cylinder" pos="0 0 {HANDLE_Z}" size="0.034 0.009" material="wrench"/>
      <geom name="wrench_handle" type="box" pos="{f(handle_pos)}" euler="{handle_euler}" size="{0.5 * (hr1 - hr0):.6g} 0.012 0.007" material="wrench"/>
      <geom name="wrench_grip" type="capsule" fromto="{0.115 * hdir[0]:.6g} {0.115 * hdir[1]:.6g} {HANDLE_Z} {0.205 * hdir[0]:.6g} {0.205 * hdir[1]:.6g} {HANDLE_Z}" size="0.011" rgba="0.1 0.1 0.1 1"/>
      <site name="handle" pos="{f(handle_site)}" size="0.006" rgba="1 1 0 0" group="3"/>
    </body>
    <body name="bolt" mocap="true" pos="{WORKPIECE_NOMINAL[0]} {WORKPIECE_NOMINAL[1]} {WORKPIECE_Z}">
      <geom name="hex_head" type="mesh" mesh="hex" material="steel"/>
    </body>
  </worldbody>
{robot.actuators_xml()}</mujoco>
"""


def load_model(sim_cfg):
    """The compiled mujoco.MjModel for `sim_cfg` (cached on the MJCF text; do not mutate it)."""
    return robot.load_mjcf(build_mjcf(sim_cfg))
