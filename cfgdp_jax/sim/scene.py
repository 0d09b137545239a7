"""The ratchet-screwing scene as an MJCF string built in Python (docs/sim.md).

World frame: z up, metres, the robot's torso faces +x, its right arm is on the -y side.

    robot   fixed-base upper body: torso, head (camera `head`), static left arm, right arm of
            6 revolute joints (spec.JOINT_NAMES[:6]) and a hand with one slide grip DoF `hand`
            (one moving finger against a fixed one) carrying the camera `wrist` and the site
            `grip` (the point between the fingers).
    table   top at TABLE_Z.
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

import functools
import math

import numpy as np

from cfgdp_jax.sim import spec

# ---- geometry (metres, radians) -------------------------------------------------------------
TABLE_Z = 0.80  # table top height
SHOULDER = (0.0, -0.20, 1.25)  # right shoulder joint centre (shoulder_yaw / shoulder_pitch)
L_UPPER = 0.32  # shoulder -> elbow
L_FORE = 0.30  # elbow -> wrist (wrist_pitch axis)
L_HAND = 0.12  # wrist -> grip site along the hand axis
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
HAND_OPEN = 0.0  # `hand` slide joint: 0 open ...
HAND_CLOSED = 0.025  # ... 0.025 m closed on the handle
HEAD_CAM_POS = (0.115, 0.0, 1.47)
HEAD_CAM_TARGET = (0.34, -0.22, TABLE_Z)

# joint ranges (rad; hand in m) in spec.JOINT_NAMES order
JOINT_RANGES = (
    (-1.6, 1.6),  # shoulder_yaw (about z)
    (-1.2, 2.4),  # shoulder_pitch (about the arm plane normal; positive = down)
    (-1.6, 1.6),  # upper_arm_roll (about the upper arm)
    (-2.8, 0.3),  # elbow (positive = down; the demonstrator uses the elbow-down branch < 0)
    (-1.0, 3.0),  # wrist_pitch (positive = down)
    (-math.pi, math.pi),  # wrist_roll (about the hand axis)
    (HAND_OPEN, HAND_CLOSED),  # hand (slide, m)
)
KP = (150.0, 200.0, 80.0, 120.0, 40.0, 20.0, 200.0)  # position-actuator gains (N m / rad, N / m)
ARMATURE = (0.10, 0.10, 0.05, 0.05, 0.02, 0.02, 0.05)
# Joint damping ~ critical for the actuator gains (implicit in MuJoCo's Euler integrator).
DAMPING = (12.0, 14.0, 5.0, 7.0, 2.0, 1.3, 6.0)
# arm + hand at reset: arm_ik((0.18, -0.36, 1.02), hand_yaw=0.3), hand open (hand above the table)
HOME_QPOS = (-0.7266, 1.4907, 0.0, -2.2614, 2.3414, -1.0266, 0.0)

MOCAP_WORKPIECE = 0  # index into d.mocap_pos / d.mocap_quat (mocap bodies in MJCF order)
MOCAP_WRENCH = 1
MOCAP_BOLT = 2


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _xyaxes_look(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` for a camera at `pos` looking at `target` (camera looks along its -z)."""
    pos, target, up = (np.asarray(a, np.float64) for a in (pos, target, up))
    z = pos - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return _fmt(np.concatenate([x, y]))


def hex_vertices(flat: float = HEX_FLAT, z0: float = HEX_Z[0], z1: float = HEX_Z[1]) -> np.ndarray:
    """12 vertices [12, 3] of a regular hexagonal prism (corners at 0, 60, ... deg)."""
    a = flat / math.sqrt(3.0)  # circumradius
    ang = np.arange(6) * (math.pi / 3)
    ring = np.stack([a * np.cos(ang), a * np.sin(ang)], 1)
    return np.concatenate([np.c_[ring, np.full(6, z0)], np.c_[ring, np.full(6, z1)]], 0)


def _wrist_camera() -> tuple[str, str]:
    """Wrist camera pose in the hand frame (x along the hand, z towards the bolt when grasping)."""
    pos = np.array([L_HAND - 0.10, 0.0, 0.035])
    # bolt head top centre seen from the grip site when the handle is grasped
    target = np.array([L_HAND - (HEX_Z[1] - HANDLE_Z) + 0.01, 0.0, HANDLE_RADIUS])
    z = pos - target
    z /= np.linalg.norm(z)
    x = np.array([0.0, -1.0, 0.0])
    y = np.cross(z, x)
    return _fmt(pos), _fmt(np.concatenate([x, y]))


def build_mjcf(sim_cfg) -> str:
    """The task's MJCF. Physics dt = 1 / (control_hz * substeps); Newton solver, pyramidal cone."""
    dt = 1.0 / (sim_cfg.control_hz * sim_cfg.substeps)
    offw, offh = max(320, sim_cfg.image_width), max(240, sim_cfg.image_height)
    hexv = _fmt(hex_vertices().ravel())
    wcam_pos, wcam_axes = _wrist_camera()
    head_axes = _xyaxes_look(HEAD_CAM_POS, HEAD_CAM_TARGET)
    sx, sy, sz = SHOULDER
    r = {n: JOINT_RANGES[i] for i, n in enumerate(spec.JOINT_NAMES)}
    g = 'contype="0" conaffinity="0"'
    phi = HANDLE_PHI0
    hdir = (math.cos(phi), math.sin(phi))
    hr0, hr1 = 0.030, 0.21  # handle box from / to (radius)
    hmid = 0.5 * (hr0 + hr1)
    handle_pos = (hmid * hdir[0], hmid * hdir[1], HANDLE_Z)
    handle_site = (HANDLE_RADIUS * hdir[0], HANDLE_RADIUS * hdir[1], HANDLE_Z)
    handle_euler = f"0 0 {phi:.6g}"
    ez = END_ZONE_CENTER

    def jnt(name, axis, kind="hinge"):
        lo, hi = r[name]
        i = spec.JOINT_NAMES.index(name)
        return (f'<joint name="{name}" type="{kind}" axis="{axis}" range="{lo:.6g} {hi:.6g}" '
                f'limited="true" armature="{ARMATURE[i]}" damping="{DAMPING[i]}"/>')

    actuators = "\n".join(
        f'    <position name="{n}" joint="{n}" kp="{KP[i]}" ctrllimited="true" '
        f'ctrlrange="{JOINT_RANGES[i][0]:.6g} {JOINT_RANGES[i][1]:.6g}"/>'
        for i, n in enumerate(spec.JOINT_NAMES))

    return f"""<mujoco model="cfgdp_screw">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt:.8g}" integrator="Euler" solver="Newton" cone="pyramidal"
          iterations="{sim_cfg.solver_iterations}" ls_iterations="{sim_cfg.ls_iterations}">
    <flag contact="disable" warmstart="disable"/>
  </option>
  <visual>
    <global offwidth="{offw}" offheight="{offh}"/>
    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
  </visual>
  <asset>
    <mesh name="hex" vertex="{hexv}"/>
    <material name="wood" rgba="0.62 0.47 0.30 1" reflectance="0"/>
    <material name="robot" rgba="0.82 0.82 0.86 1" reflectance="0"/>
    <material name="joint" rgba="0.25 0.25 0.30 1" reflectance="0"/>
    <material name="steel" rgba="0.85 0.85 0.80 1" specular="0.2" reflectance="0"/>
    <material name="wrench" rgba="0.15 0.25 0.65 1" reflectance="0"/>
    <material name="plate" rgba="0.45 0.45 0.48 1" reflectance="0"/>
    <material name="zone" rgba="0.2 0.75 0.3 1" reflectance="0"/>
    <material name="floor" rgba="0.3 0.3 0.32 1" reflectance="0"/>
  </asset>
  <default>
    <geom {g} group="0"/>
  </default>
  <worldbody>
    <light name="key" directional="true" castshadow="false" pos="0.6 0.4 2.5" dir="-0.3 -0.3 -1"
           diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1"/>
    <light name="fill" directional="true" castshadow="false" pos="1.5 -1 2" dir="-0.6 0.4 -0.6"
           diffuse="0.25 0.25 0.25" specular="0 0 0"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor"/>
    <geom name="table" type="box" pos="0.55 -0.15 {TABLE_Z / 2:.6g}" size="0.36 0.50 {TABLE_Z / 2:.6g}" material="wood"/>
    <geom name="end_zone" type="box" pos="{ez[0]} {ez[1]} {TABLE_Z + 0.001:.6g}" size="{END_ZONE_HALF[0]} {END_ZONE_HALF[1]} 0.001" material="zone"/>
    <body name="torso" pos="-0.10 0 0">
      <geom name="pelvis" type="box" pos="0 0 0.80" size="0.10 0.16 0.08" material="joint"/>
      <geom name="chest" type="capsule" fromto="0 0 0.85 0 0 1.22" size="0.13" material="robot"/>
      <geom name="shoulders" type="capsule" fromto="0.10 0.20 1.25 0.10 -0.20 1.25" size="0.06" material="robot"/>
      <geom name="neck" type="capsule" fromto="0.10 0 1.26 0.10 0 1.36" size="0.04" material="joint"/>
      <geom name="left_arm" type="capsule" fromto="0.10 0.22 1.25 0.12 0.26 0.95" size="0.045" material="robot"/>
      <body name="head" pos="0.10 0 1.45">
        <geom name="skull" type="sphere" size="0.09" material="robot"/>
        <geom name="visor" type="box" pos="0.07 0 0.01" size="0.03 0.07 0.03" material="joint"/>
      </body>
    </body>
    <camera name="head" pos="{_fmt(HEAD_CAM_POS)}" xyaxes="{head_axes}" fovy="62"/>
    <body name="shoulder_yaw_link" pos="{sx} {sy} {sz}" gravcomp="1">
      {jnt("shoulder_yaw", "0 0 1")}
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.002 0.002 0.002"/>
      <geom type="sphere" size="0.055" material="joint"/>
      <body name="shoulder_pitch_link" gravcomp="1">
        {jnt("shoulder_pitch", "0 1 0")}
        <inertial pos="0 0 0" mass="0.3" diaginertia="0.001 0.001 0.001"/>
        <body name="upper_arm" gravcomp="1">
          {jnt("upper_arm_roll", "1 0 0")}
          <inertial pos="{L_UPPER / 2} 0 0" mass="1.5" diaginertia="0.002 0.013 0.013"/>
          <geom type="capsule" fromto="0.04 0 0 {L_UPPER - 0.03} 0 0" size="0.042" material="robot"/>
          <body name="forearm" pos="{L_UPPER} 0 0" gravcomp="1">
            {jnt("elbow", "0 1 0")}
            <inertial pos="{L_FORE / 2} 0 0" mass="1.0" diaginertia="0.001 0.008 0.008"/>
            <geom type="sphere" size="0.045" material="joint"/>
            <geom type="capsule" fromto="0.03 0 0 {L_FORE - 0.03} 0 0" size="0.035" material="robot"/>
            <body name="wrist" pos="{L_FORE} 0 0" gravcomp="1">
              {jnt("wrist_pitch", "0 1 0")}
              <inertial pos="0.01 0 0" mass="0.2" diaginertia="0.0003 0.0003 0.0003"/>
              <geom type="sphere" size="0.032" material="joint"/>
              <body name="hand" gravcomp="1">
                {jnt("wrist_roll", "1 0 0")}
                <inertial pos="0.06 0 0" mass="0.4" diaginertia="0.0005 0.0008 0.0008"/>
                <geom name="palm" type="box" pos="{L_HAND - 0.055} 0 0" size="0.035 0.05 0.022" material="robot"/>
                <geom name="thumb" type="box" pos="{L_HAND - 0.005} -0.018 0" size="0.022 0.006 0.016" material="joint"/>
                <site name="grip" pos="{L_HAND} 0 0" size="0.006" rgba="1 0 0 0" group="3"/>
                <camera name="wrist" pos="{wcam_pos}" xyaxes="{wcam_axes}" fovy="80"/>
                <body name="finger" pos="{L_HAND - 0.005} 0.043 0" gravcomp="1">
                  {jnt("hand", "0 -1 0", kind="slide")}
                  <inertial pos="0 0 0" mass="0.05" diaginertia="0.00002 0.00002 0.00002"/>
                  <geom name="finger" type="box" size="0.022 0.006 0.016" material="joint"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="workpiece" mocap="true" pos="{WORKPIECE_NOMINAL[0]} {WORKPIECE_NOMINAL[1]} {WORKPIECE_Z}">
      <geom name="plate" type="box" pos="0 0 {PLATE_HALF[2]}" size="{_fmt(PLATE_HALF)}" material="plate"/>
      <geom name="washer" type="cylinder" pos="0 0 0.021" size="0.026 0.001" material="steel"/>
    </body>
    <body name="wrench" mocap="true" pos="{WORKPIECE_NOMINAL[0]} {WORKPIECE_NOMINAL[1]} {WORKPIECE_Z}">
      <inertial pos="{handle_pos[0]:.6g} {handle_pos[1]:.6g} {HANDLE_Z}" mass="0.3" diaginertia="0.0002 0.002 0.002"/>
      <geom name="wrench_ring" type="cylinder" pos="0 0 {HANDLE_Z}" size="0.034 0.009" material="wrench"/>
      <geom name="wrench_handle" type="box" pos="{_fmt(handle_pos)}" euler="{handle_euler}" size="{0.5 * (hr1 - hr0):.6g} 0.012 0.007" material="wrench"/>
      <geom name="wrench_grip" type="capsule" fromto="{0.115 * hdir[0]:.6g} {0.115 * hdir[1]:.6g} {HANDLE_Z} {0.205 * hdir[0]:.6g} {0.205 * hdir[1]:.6g} {HANDLE_Z}" size="0.011" rgba="0.1 0.1 0.1 1"/>
      <site name="handle" pos="{_fmt(handle_site)}" size="0.006" rgba="1 1 0 0" group="3"/>
    </body>
    <body name="bolt" mocap="true" pos="{WORKPIECE_NOMINAL[0]} {WORKPIECE_NOMINAL[1]} {WORKPIECE_Z}">
      <geom name="hex_head" type="mesh" mesh="hex" material="steel"/>
    </body>
  </worldbody>
  <actuator>
{actuators}
  </actuator>
</mujoco>
"""


@functools.lru_cache(maxsize=8)
def _load_cached(xml: str):
    import mujoco

    return mujoco.MjModel.from_xml_string(xml)


def load_model(sim_cfg):
    """The compiled mujoco.MjModel for `sim_cfg` (cached on the MJCF text; do not mutate it)."""
    return _load_cached(build_mjcf(sim_cfg))
