"""The button-pressing task as gymnax-style pure functions (the contract of sim/env.py).

    env = make_env(sim_cfg)                      # sim.env.Env: the same NamedTuple
    state = env.reset(key)                       # or env.reset(key, params), env.reset_to(pose)
    state = env.step(state, action)              # action: float32[7] absolute joint targets
    obs = env.observe(state)                     # dict: qpos[7], qvel[7], timestep, cycles,
                                                 # travel (m), pressing, in_end_zone, phase,
                                                 # done, success, rested
    env.render_inputs(state)                     # qpos / mocap arrays for sim/render.py

The robot, its actuators, the end-zone, the 10 Hz control step (`substeps` MJX steps), the
frozen state after `done`, the per-episode EnvParams (K, timeout, rest, clock perturbations)
and the rest / termination rules are those of the screwing task (tasks/screw/env.py). The task:
press the button K = sim.cycles times, then retract to the end-zone and rest.

Task logic (per control step):
- presser point: the finger tips, scene.PRESS_TIP past the grip site along the hand axis.
- travel (kinematic button, see scene.py for why): clip(CAP_TOP_REST - presser z, 0, TRAVEL)
  while the presser is within PRESS_RADIUS of the button's axis (horizontally), else 0; the cap
  mocap body is set CAP_TOP_REST - travel. At travel 0 the scene is exactly the one at reset.
- press counter with hysteresis: while armed, a press counts once travel >= COUNT_FRAC *
  TRAVEL, then the counter disarms; it re-arms once travel <= REARM_FRAC * TRAVEL (the
  button came back up). So a stroke counts once, and a half press not at all.
- pressing: travel > 0 (the presser is on the cap; the screwing task's `grasped`).
- in_end_zone, resting (in the zone, not pressing, grip site speed < REST_SPEED), done (rested
  rest_steps consecutive steps, or S_t reached max_steps), success (done by rest with
  cycles == K) as in tasks/screw/env.py; `rested` = done by rest (not by timeout).
- phase (spec.PHASES): done -> 4; the presser touched the
  button before and is within NEAR_DIST of its axis -> press (1); touched before and in the
  zone -> rest (3); touched before -> retract (2); else reach (0).
- clock perturbation (sim.hold_steps / sim.hold_at, evaluation only): the arm and the task
  stand still for hold_steps control steps from the first touch of the button (hold_at = 0)
  or from the step press hold_at is counted.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco

from cfgdp_jax.runtime import filtered_stdout
from cfgdp_jax.sim import robot
from cfgdp_jax.sim.env import Env, finish_step, yaw_quat
from cfgdp_jax.tasks.press import scene
from cfgdp_jax.tasks.press.spec import PHASE_INDEX

with filtered_stdout():
    from mujoco import mjx

COUNT_FRAC = 0.7  # a press counts once the travel passes this fraction of TRAVEL
REARM_FRAC = 0.3  # the counter re-arms once the travel is back below this fraction
NEAR_DIST = 0.06  # m, presser within this horizontal distance of the axis: phase "press"
REST_SPEED = 0.10  # m/s, grip site speed under which the hand counts as resting


class EnvParams(NamedTuple):
    """Per-episode task settings (traced, so they can differ across vmapped envs); the fields
    of the screwing task's, so the clock perturbations of evaluation apply unchanged."""

    required_cycles: jax.Array  # int32, K presses
    max_steps: jax.Array  # int32, timeout in control steps
    rest_steps: jax.Array  # int32, control steps of rest in the end-zone that end the episode
    hold_steps: jax.Array  # int32, the clock perturbation's length (0: none; sim.hold_steps)
    hold_at: jax.Array  # int32, when it starts: 0 at the first touch, k once press k is counted
    arm_speed: jax.Array  # f32, fraction of the way the joint targets move a step (1: as commanded)


class TaskState(NamedTuple):
    travel: jax.Array  # f32, m, the cap's travel (0 = up)
    armed: jax.Array  # bool, the next stroke past the count threshold counts
    cycles: jax.Array  # int32, presses counted
    pressing: jax.Array  # bool, the presser is on the cap (travel > 0)
    ever_pressed: jax.Array  # bool, the presser has touched the cap
    near: jax.Array  # bool, the presser is within NEAR_DIST of the button's axis
    rest_count: jax.Array  # int32, consecutive resting control steps
    grip_prev: jax.Array  # f32[3], grip site position at the previous control step (m)
    in_end_zone: jax.Array  # bool
    phase: jax.Array  # int32, index into spec.PHASES
    done: jax.Array  # bool
    success: jax.Array  # bool
    hold_left: jax.Array  # int32, control steps the arm is still held for (clock perturbation)
    hold_done: jax.Array  # bool, the perturbation has started (it happens once)


class EnvState(NamedTuple):
    data: mjx.Data
    task: TaskState
    timestep: jax.Array  # int32, S_t: control steps since reset
    pose: jax.Array  # f32[3]: plate x (m), y (m), yaw (rad)
    params: EnvParams


def mocap_for(pose, travel):
    """mocap_pos [2, 3], mocap_quat [2, 4] for plate `pose` (x, y, yaw) and cap travel (m)."""
    pose = jnp.asarray(pose, jnp.float32)
    plate = jnp.stack([pose[0], pose[1], jnp.float32(scene.PLATE_Z)])
    cap = jnp.stack([pose[0], pose[1], jnp.float32(scene.CAP_TOP_REST) - jnp.asarray(travel, jnp.float32)])
    q = yaw_quat(pose[2])
    return jnp.stack([plate, cap]), jnp.stack([q, q])


def presser(d, grip_id):
    """The presser point (finger tips) f32[3] of mjx data `d` with site kinematics up to date."""
    return d.site_xpos[grip_id] + scene.PRESS_TIP * d.site_xmat[grip_id][:, 0]


def travel_at(pose, tip):
    """The cap's travel (m) with the presser at `tip`: pure, the button's whole mechanism."""
    over = jnp.hypot(tip[0] - pose[0], tip[1] - pose[1]) < scene.PRESS_RADIUS
    return jnp.where(over, jnp.clip(jnp.float32(scene.CAP_TOP_REST) - tip[2], 0.0, scene.TRAVEL), 0.0)


def make_env(sim_cfg) -> Env:
    """Build the MuJoCo / MJX models of the press scene for `sim_cfg` and the env's functions."""
    sim_cfg.validate()
    m = scene.load_model(sim_cfg)
    device = jax.local_devices()[0]
    mx = mjx.put_model(m, device=device)
    grip_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "grip")
    ctrl_lo = jnp.asarray(m.actuator_ctrlrange[:, 0], jnp.float32)
    ctrl_hi = jnp.asarray(m.actuator_ctrlrange[:, 1], jnp.float32)
    home = jnp.asarray(robot.HOME_QPOS, jnp.float32)
    zone_lo = jnp.asarray([scene.END_ZONE_CENTER[0] - scene.END_ZONE_HALF[0],
                           scene.END_ZONE_CENTER[1] - scene.END_ZONE_HALF[1], robot.TABLE_Z], jnp.float32)
    zone_hi = jnp.asarray([scene.END_ZONE_CENTER[0] + scene.END_ZONE_HALF[0],
                           scene.END_ZONE_CENTER[1] + scene.END_ZONE_HALF[1],
                           robot.TABLE_Z + 2 * scene.END_ZONE_HALF[2]], jnp.float32)
    if m.nq != 7 or m.nmocap != scene.NMOCAP:
        raise ValueError(f"press scene: expected nq=7 and {scene.NMOCAP} mocap bodies, got nq={m.nq}, "
                         f"nmocap={m.nmocap}")
    default_params = EnvParams(jnp.int32(sim_cfg.cycles), jnp.int32(sim_cfg.max_steps),
                               jnp.int32(sim_cfg.rest_steps), jnp.int32(sim_cfg.hold_steps),
                               jnp.int32(sim_cfg.hold_at), jnp.float32(sim_cfg.arm_speed))
    xy_r = float(sim_cfg.workpiece_xy_range)
    yaw_r = math.radians(sim_cfg.workpiece_yaw_range_deg)
    count_at, rearm_at = COUNT_FRAC * scene.TRAVEL, REARM_FRAC * scene.TRAVEL

    def sample_pose(key):
        u = jax.random.uniform(key, (3,), jnp.float32, -1.0, 1.0)
        return jnp.stack([scene.PLATE_NOMINAL[0] + xy_r * u[0], scene.PLATE_NOMINAL[1] + xy_r * u[1],
                          yaw_r * u[2]])

    def reset_to(pose, params=None):
        params = default_params if params is None else params
        pose = jnp.asarray(pose, jnp.float32)
        d = mjx.make_data(mx, device=device)
        f0, b0, i0 = jnp.float32(0.0), jnp.bool_(False), jnp.int32(0)
        mpos, mquat = mocap_for(pose, f0)
        d = d.replace(qpos=d.qpos.at[:7].set(home), ctrl=home, mocap_pos=mpos, mocap_quat=mquat)
        d = mjx.forward(mx, d)
        task = TaskState(travel=f0, armed=jnp.bool_(True), cycles=i0, pressing=b0, ever_pressed=b0, near=b0,
                         rest_count=i0, grip_prev=d.site_xpos[grip_id], in_end_zone=b0,
                         phase=jnp.int32(PHASE_INDEX["reach"]), done=b0, success=b0, hold_left=i0,
                         hold_done=b0)
        return EnvState(d, task, i0, pose, params)

    def reset(key, params=None):
        return reset_to(sample_pose(key), params)

    def physics(d):
        return jax.lax.fori_loop(0, sim_cfg.substeps, lambda _, x: mjx.step(mx, x), d)

    def step(state: EnvState, action) -> EnvState:
        action = jnp.clip(jnp.asarray(action, jnp.float32), ctrl_lo, ctrl_hi)
        p = state.params
        slow = state.data.ctrl + p.arm_speed * (action - state.data.ctrl)
        action = jnp.where(p.arm_speed < 1.0, slow, action)
        d = physics(state.data.replace(ctrl=action))
        kin = mjx.kinematics(mx, d)
        d = d.replace(site_xpos=kin.site_xpos, site_xmat=kin.site_xmat)  # sites at the new qpos
        tk, pose = state.task, state.pose
        grip = d.site_xpos[grip_id]
        tip = presser(d, grip_id)
        travel = travel_at(pose, tip)
        pressing = travel > 0.0
        near = jnp.hypot(tip[0] - pose[0], tip[1] - pose[1]) < NEAR_DIST
        first_touch = pressing & ~tk.ever_pressed
        ever = tk.ever_pressed | pressing
        # press counter with hysteresis: once per stroke past count_at, re-armed below rearm_at
        count = tk.armed & (travel >= count_at)
        armed = jnp.where(tk.armed, ~count, travel <= rearm_at)
        cycles = tk.cycles + count.astype(jnp.int32)
        # end-zone, rest, termination (as tasks/screw/env.py)
        in_zone = jnp.all((grip >= zone_lo) & (grip <= zone_hi))
        speed = jnp.linalg.norm(grip - tk.grip_prev) * sim_cfg.control_hz
        resting = in_zone & ~pressing & (speed < REST_SPEED)
        rest_count = jnp.where(resting, tk.rest_count + 1, 0)
        t = state.timestep + 1
        by_rest = rest_count >= p.rest_steps
        done = by_rest | (t >= p.max_steps)
        success = by_rest & (cycles == p.required_cycles)
        phase = jnp.where(done, PHASE_INDEX["done"],
                          jnp.where(ever & near, PHASE_INDEX["press"],
                                    jnp.where(ever & in_zone, PHASE_INDEX["rest"],
                                              jnp.where(ever, PHASE_INDEX["retract"], PHASE_INDEX["reach"]))))
        mpos, mquat = mocap_for(pose, travel)
        d = d.replace(mocap_pos=mpos, mocap_quat=mquat)
        start = ((p.hold_at == 0) & first_touch) | ((p.hold_at >= 1) & count & (cycles == p.hold_at))
        start = start & ~tk.hold_done & (p.hold_steps > 0)
        task = TaskState(travel, armed, cycles, pressing, ever, near, rest_count, grip, in_zone,
                         phase.astype(jnp.int32), done, success, jnp.where(start, p.hold_steps, 0),
                         tk.hold_done | start)
        new = EnvState(d, task, t, pose, p)
        return finish_step(state, new, PHASE_INDEX["done"])  # the clock perturbation's hold, done's freeze

    def observe(state: EnvState) -> dict:
        d, tk = state.data, state.task
        return {"qpos": d.qpos[:7], "qvel": d.qvel[:7], "timestep": state.timestep, "cycles": tk.cycles,
                "travel": tk.travel, "pressing": tk.pressing, "in_end_zone": tk.in_end_zone,
                "phase": tk.phase, "done": tk.done, "success": tk.success,
                "rested": tk.rest_count >= state.params.rest_steps}

    def render_inputs(state: EnvState) -> dict:
        d = state.data
        return {"qpos": d.qpos, "mocap_pos": d.mocap_pos, "mocap_quat": d.mocap_quat}

    return Env(sim_cfg, m, mx, default_params, reset, reset_to, step, observe, render_inputs, sample_pose)
