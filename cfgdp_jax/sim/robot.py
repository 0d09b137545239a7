"""The simulated robot every task builds its scene on: a fixed-base upper body with a head
camera `head`, a static left arm and a right arm of 6 revolute joints (spec.JOINT_NAMES[:6])
ending in a hand with one slide grip DoF `hand` (one moving finger against a fixed one) that
carries the camera `wrist` and the site `grip` (the point between the fingers). Position
actuators on the 7 joints; no collisions (every geom has contype = conaffinity = 0).

World frame: z up, metres; the torso faces +x, the right arm is on the -y side. A task's MJCF
(tasks/<name>/scene.py) is assembled from the pieces below, in this order:

    <mujoco model=...>  compiler_xml()  option_xml(sim_cfg)  visual_xml(sim_cfg)
    <asset> [the task's meshes] ROBOT_MATERIALS [the task's materials] FLOOR_MATERIAL </asset>
    default_xml()
    <worldbody> LIGHTS_XML floor_xml() [the task's world: table, objects]
                torso_xml() head_camera_xml() arm_xml() [mocap bodies ...] </worldbody>
    actuators_xml()
    </mujoco>
"""

from __future__ import annotations

import functools
import math

import numpy as np

from cfgdp_jax.sim import spec

# ---- geometry (metres, radians) -------------------------------------------------------------
TABLE_Z = 0.80  # table top height (the robot's work surface)
SHOULDER = (0.0, -0.20, 1.25)  # right shoulder joint centre (shoulder_yaw / shoulder_pitch)
L_UPPER = 0.32  # shoulder -> elbow
L_FORE = 0.30  # elbow -> wrist (wrist_pitch axis)
L_HAND = 0.12  # wrist -> grip site along the hand axis
HAND_OPEN = 0.0  # `hand` slide joint: 0 open ...
HAND_CLOSED = 0.025  # ... 0.025 m closed
HEAD_CAM_POS = (0.115, 0.0, 1.47)
HEAD_CAM_TARGET = (0.34, -0.22, TABLE_Z)

# joint ranges (rad; hand in m) in spec.JOINT_NAMES order
JOINT_RANGES = (
    (-1.6, 1.6),  # shoulder_yaw (about z)
    (-1.2, 2.4),  # shoulder_pitch (about the arm plane normal; positive = down)
    (-1.6, 1.6),  # upper_arm_roll (about the upper arm)
    (-2.8, 0.3),  # elbow (positive = down; the demonstrators use the elbow-down branch < 0)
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


def fmt(v) -> str:
    """Numbers as an MJCF attribute value ("0.1 0.2 0.3")."""
    return " ".join(f"{float(x):.6g}" for x in v)


def xyaxes_look(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` for a camera at `pos` looking at `target` (camera looks along its -z)."""
    pos, target, up = (np.asarray(a, np.float64) for a in (pos, target, up))
    z = pos - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return fmt(np.concatenate([x, y]))


def wrist_camera(target) -> tuple[str, str]:
    """Wrist camera (pos, xyaxes) in the hand frame (x along the hand, z towards `target`, a
    point in the hand frame: what the camera looks at while the task's tool is held)."""
    pos = np.array([L_HAND - 0.10, 0.0, 0.035])
    z = pos - np.asarray(target, np.float64)
    z /= np.linalg.norm(z)
    x = np.array([0.0, -1.0, 0.0])
    y = np.cross(z, x)
    return fmt(pos), fmt(np.concatenate([x, y]))


def compiler_xml() -> str:
    return '  <compiler angle="radian" autolimits="true"/>\n'


def option_xml(sim_cfg) -> str:
    """Physics dt = 1 / (control_hz * substeps); Newton solver, pyramidal cone, no contacts."""
    dt = 1.0 / (sim_cfg.control_hz * sim_cfg.substeps)
    return (f'  <option timestep="{dt:.8g}" integrator="Euler" solver="Newton" cone="pyramidal"\n'
            f'          iterations="{sim_cfg.solver_iterations}" ls_iterations="{sim_cfg.ls_iterations}">\n'
            '    <flag contact="disable" warmstart="disable"/>\n'
            '  </option>\n')


def visual_xml(sim_cfg) -> str:
    offw, offh = max(320, sim_cfg.image_width), max(240, sim_cfg.image_height)
    return ('  <visual>\n'
            f'    <global offwidth="{offw}" offheight="{offh}"/>\n'
            '    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8"/>\n'
            '    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0 0 0"/>\n'
            '  </visual>\n')


ROBOT_MATERIALS = """    <material name="wood" rgba="0.62 0.47 0.30 1" reflectance="0"/>
    <material name="robot" rgba="0.82 0.82 0.86 1" reflectance="0"/>
    <material name="joint" rgba="0.25 0.25 0.30 1" reflectance="0"/>
"""
FLOOR_MATERIAL = '    <material name="floor" rgba="0.3 0.3 0.32 1" reflectance="0"/>\n'
GEOM_DEFAULTS = 'contype="0" conaffinity="0"'


def default_xml() -> str:
    return f'  <default>\n    <geom {GEOM_DEFAULTS} group="0"/>\n  </default>\n'


LIGHTS_XML = """    <light name="key" directional="true" castshadow="false" pos="0.6 0.4 2.5" dir="-0.3 -0.3 -1"
           diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1"/>
    <light name="fill" directional="true" castshadow="false" pos="1.5 -1 2" dir="-0.6 0.4 -0.6"
           diffuse="0.25 0.25 0.25" specular="0 0 0"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor"/>
"""


def table_xml() -> str:
    """The table in front of the robot (top at TABLE_Z)."""
    return (f'    <geom name="table" type="box" pos="0.55 -0.15 {TABLE_Z / 2:.6g}" '
            f'size="0.36 0.50 {TABLE_Z / 2:.6g}" material="wood"/>\n')


TORSO_XML = """    <body name="torso" pos="-0.10 0 0">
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
"""


def head_camera_xml() -> str:
    return (f'    <camera name="head" pos="{fmt(HEAD_CAM_POS)}" '
            f'xyaxes="{xyaxes_look(HEAD_CAM_POS, HEAD_CAM_TARGET)}" fovy="62"/>\n')


def _jnt(name, axis, kind="hinge"):
    lo, hi = JOINT_RANGES[spec.JOINT_NAMES.index(name)]
    i = spec.JOINT_NAMES.index(name)
    return (f'<joint name="{name}" type="{kind}" axis="{axis}" range="{lo:.6g} {hi:.6g}" '
            f'limited="true" armature="{ARMATURE[i]}" damping="{DAMPING[i]}"/>')


def arm_xml(wrist_target) -> str:
    """The right arm and hand (the 7 joints, the `grip` site, the `wrist` camera looking at
    `wrist_target`, a point in the hand frame: see wrist_camera)."""
    sx, sy, sz = SHOULDER
    wcam_pos, wcam_axes = wrist_camera(wrist_target)
    return f"""    <body name="shoulder_yaw_link" pos="{sx} {sy} {sz}" gravcomp="1">
      {_jnt("shoulder_yaw", "0 0 1")}
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.002 0.002 0.002"/>
      <geom type="sphere" size="0.055" material="joint"/>
      <body name="shoulder_pitch_link" gravcomp="1">
        {_jnt("shoulder_pitch", "0 1 0")}
        <inertial pos="0 0 0" mass="0.3" diaginertia="0.001 0.001 0.001"/>
        <body name="upper_arm" gravcomp="1">
          {_jnt("upper_arm_roll", "1 0 0")}
          <inertial pos="{L_UPPER / 2} 0 0" mass="1.5" diaginertia="0.002 0.013 0.013"/>
          <geom type="capsule" fromto="0.04 0 0 {L_UPPER - 0.03} 0 0" size="0.042" material="robot"/>
          <body name="forearm" pos="{L_UPPER} 0 0" gravcomp="1">
            {_jnt("elbow", "0 1 0")}
            <inertial pos="{L_FORE / 2} 0 0" mass="1.0" diaginertia="0.001 0.008 0.008"/>
            <geom type="sphere" size="0.045" material="joint"/>
            <geom type="capsule" fromto="0.03 0 0 {L_FORE - 0.03} 0 0" size="0.035" material="robot"/>
            <body name="wrist" pos="{L_FORE} 0 0" gravcomp="1">
              {_jnt("wrist_pitch", "0 1 0")}
              <inertial pos="0.01 0 0" mass="0.2" diaginertia="0.0003 0.0003 0.0003"/>
              <geom type="sphere" size="0.032" material="joint"/>
              <body name="hand" gravcomp="1">
                {_jnt("wrist_roll", "1 0 0")}
                <inertial pos="0.06 0 0" mass="0.4" diaginertia="0.0005 0.0008 0.0008"/>
                <geom name="palm" type="box" pos="{L_HAND - 0.055} 0 0" size="0.035 0.05 0.022" material="robot"/>
                <geom name="thumb" type="box" pos="{L_HAND - 0.005} -0.018 0" size="0.022 0.006 0.016" material="joint"/>
                <site name="grip" pos="{L_HAND} 0 0" size="0.006" rgba="1 0 0 0" group="3"/>
                <camera name="wrist" pos="{wcam_pos}" xyaxes="{wcam_axes}" fovy="80"/>
                <body name="finger" pos="{L_HAND - 0.005} 0.043 0" gravcomp="1">
                  {_jnt("hand", "0 -1 0", kind="slide")}
                  <inertial pos="0 0 0" mass="0.05" diaginertia="0.00002 0.00002 0.00002"/>
                  <geom name="finger" type="box" size="0.022 0.006 0.016" material="joint"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
"""


def actuators_xml() -> str:
    lines = "\n".join(
        f'    <position name="{n}" joint="{n}" kp="{KP[i]}" ctrllimited="true" '
        f'ctrlrange="{JOINT_RANGES[i][0]:.6g} {JOINT_RANGES[i][1]:.6g}"/>'
        for i, n in enumerate(spec.JOINT_NAMES))
    return f"  <actuator>\n{lines}\n  </actuator>\n"


@functools.lru_cache(maxsize=8)
def load_mjcf(xml: str):
    """The compiled mujoco.MjModel of a scene's MJCF text, cached on the text (a task's
    `scene.load_model`; do not mutate it)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(xml)
