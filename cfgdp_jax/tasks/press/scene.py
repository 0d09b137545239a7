"""The button-pressing scene: the shared robot (sim/robot.py) at the table, the screwing task's
end-zone, and a push button on a plate where the screwing task has its workpiece.

    plate   MOCAP body (per-environment pose x, y, yaw in d.mocap_pos / d.mocap_quat, drawn
            like the screwing task's workpiece): a plate with the button's housing at its
            centre and a dark mark at one end (its yaw is visible).
    cap     MOCAP body: the button's cap on the plate's axis; the task logic sets its height,
            CAP_TOP_REST minus the button's travel (0 .. TRAVEL).

The button is kinematic, for the reason the screwing task's wrench is (tasks/screw/scene.py): MJX
(3.17) writes d.mocap_pos/quat after the kinematic tree pass, so a slide joint under the
per-environment plate would stay at the nominal pose, and a spring-loaded top-level slide
pressed by the hand would need contacts, which the whole scene disables (MJX then runs no
collision code). So the cap is a top-level mocap body and the physics keeps the 7 actuated
DoFs (nq = nv = 7). The travel follows the presser point (the finger tips, PRESS_TIP past the
grip site along the hand axis) down while it is over the cap, and springs back with it: with
the presser away or above the cap the travel is exactly 0 and the cap is exactly where it was
before the first press (nothing counts on the button, nothing lights). Limitation (as the
wrench's): the arm feels no reaction force, and a presser that comes in sideways below the
cap's top pushes the cap down at once.
"""

from __future__ import annotations


from cfgdp_jax.sim import robot

PLATE_NOMINAL = (0.36, -0.10)  # plate (button axis) x, y at zero offset (the screwing task's workpiece's)
END_ZONE_CENTER = (0.33, -0.44)  # x, y on the table (the screwing task's end-zone)
END_ZONE_HALF = (0.07, 0.05, 0.08)  # half extents; z spans [TABLE_Z, TABLE_Z + 2 * half_z]
PLATE_Z = robot.TABLE_Z  # plate frame origin: on the table top, on the button axis
PLATE_HALF = (0.07, 0.07, 0.01)
HOUSING_RADIUS, HOUSING_HALF_H = 0.032, 0.004  # housing ring on the plate
CAP_RADIUS = 0.022
CAP_HEIGHT = 0.020  # the cap's height (its lower part sinks into the housing when pressed)
CAP_TOP_REST = robot.TABLE_Z + 2 * PLATE_HALF[2] + 2 * HOUSING_HALF_H + 0.012  # 0.84 m
TRAVEL = 0.010  # m, full travel of the cap
PRESS_TIP = 0.017  # m, finger tips past the grip site along the hand axis (sim/robot.py's fingers)
PRESS_RADIUS = CAP_RADIUS + 0.008  # presser within this horizontal distance of the axis presses it
WRIST_LOOK = 0.05  # m past the finger tips along the hand: where the wrist camera looks

MOCAP_PLATE = 0  # index into d.mocap_pos / d.mocap_quat (mocap bodies in MJCF order)
MOCAP_CAP = 1
NMOCAP = 2

_ASSETS = """    <material name="button" rgba="0.80 0.12 0.10 1" reflectance="0"/>
    <material name="housing" rgba="0.12 0.12 0.14 1" reflectance="0"/>
    <material name="plate" rgba="0.45 0.45 0.48 1" reflectance="0"/>
    <material name="zone" rgba="0.2 0.75 0.3 1" reflectance="0"/>
"""


def objects_mjcf() -> str:
    """The plate and the cap (top-level mocap bodies at the nominal pose)."""
    x, y = PLATE_NOMINAL
    ph = PLATE_HALF
    hz = 2 * ph[2] + HOUSING_HALF_H
    return f"""    <body name="plate" mocap="true" pos="{x} {y} {PLATE_Z}">
      <geom name="plate" type="box" pos="0 0 {ph[2]}" size="{ph[0]} {ph[1]} {ph[2]}" material="plate"/>
      <geom name="plate_mark" type="box" pos="{ph[0] - 0.012:.6g} 0 {2 * ph[2] + 0.0005:.6g}" size="0.006 0.03 0.0005" material="housing"/>
      <geom name="housing" type="cylinder" pos="0 0 {hz:.6g}" size="{HOUSING_RADIUS} {HOUSING_HALF_H}" material="housing"/>
    </body>
    <body name="cap" mocap="true" pos="{x} {y} {CAP_TOP_REST:.6g}">
      <geom name="cap" type="cylinder" pos="0 0 {-CAP_HEIGHT / 2:.6g}" size="{CAP_RADIUS} {CAP_HEIGHT / 2:.6g}" material="button"/>
    </body>"""


def build_mjcf(sim_cfg) -> str:
    """The press task's MJCF: the robot (sim/robot.py) at the table, the end-zone, the plate and
    the button's cap. The wrist camera looks along the hand past the finger tips, at the cap
    when the hand hovers above it."""
    wrist_target = (robot.L_HAND + PRESS_TIP + WRIST_LOOK, 0.0, 0.03)
    ez = END_ZONE_CENTER
    return f"""<mujoco model="cfgdp_press">
{robot.compiler_xml()}{robot.option_xml(sim_cfg)}{robot.visual_xml(sim_cfg)}  <asset>
{robot.ROBOT_MATERIALS}{_ASSETS}{robot.FLOOR_MATERIAL}  </asset>
{robot.default_xml()}  <worldbody>
{robot.LIGHTS_XML}{robot.table_xml()}    <geom name="end_zone" type="box" pos="{ez[0]} {ez[1]} {robot.TABLE_Z + 0.001:.6g}" size="{END_ZONE_HALF[0]} {END_ZONE_HALF[1]} 0.001" material="zone"/>
{robot.TORSO_XML}{robot.head_camera_xml()}{robot.arm_xml(wrist_target)}{objects_mjcf()}
  </worldbody>
{robot.actuators_xml()}</mujoco>
"""


def load_model(sim_cfg):
    """The compiled mujoco.MjModel for `sim_cfg` (cached on the MJCF text; do not mutate it)."""
    return robot.load_mjcf(build_mjcf(sim_cfg))
