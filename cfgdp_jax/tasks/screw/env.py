"""The screwing task's environment (the contract: sim/env.py), pure functions over a pytree
state (MJX physics).

    env = make_env(sim_cfg)
    state = env.reset(key)                       # or env.reset(key, params), env.reset_to(pose)
    state = env.step(state, action)              # action: float32[7] absolute joint targets
    obs = env.observe(state)                     # dict: qpos[7], qvel[7], timestep, cycles,
                                                 # bolt_angle, grasped, in_end_zone, phase,
                                                 # done, success, wrench_angle (rad),
                                                 # rested (ended by the rest, not the timeout)
    env.render_inputs(state)                     # qpos / mocap arrays for sim/render.py

All functions are pure and trace under jit / vmap (vmap over the leading axis of `state` and
`action`, and of `key` for reset). One `step` is one 10 Hz control step: `substeps` MJX
physics steps (lax.fori_loop) followed by the task logic below. Once `done` the state is
frozen: `step` returns it unchanged, so batched rollouts of different lengths are easy.

Task logic (per control step; angles in rad, tightening positive):
- wrench angle w (kinematic, see scene.py for why): while grasped it follows the grip site's
  angle about the bolt axis (offset fixed at the grasp, so grasping causes no jump); the
  wrench mocap body is set to yaw = workpiece yaw - w. The grasp slips (releases) when the grip
  site is more than SLIP_DIST from the handle site (radially or vertically).
- ratchet: bolt_angle += max(0, w - w_prev) (the bolt turns only with tightening motion); the
  bolt mocap body is set to yaw = workpiece yaw - bolt_angle and sunk sink_per_rad * bolt_angle
  (sim.bolt_sink_mm per 60 deg).
- cycle counter: while armed, track the stroke's low point; once w - low >= 45 deg count a
  cycle and disarm, then track the high point; it re-arms once the wrench comes back 45 deg.
- grasp: engages when the hand joint is closed (> 60 % of its range) within GRASP_DIST of the
  handle site, releases when the hand opens (< 30 %) or slips.
- in_end_zone: grip site inside the end-zone box; resting: in the zone, not grasped, grip site
  speed < REST_SPEED. done: rested `rest_steps` consecutive control steps, or S_t reached
  `max_steps` (timeout). success: done by rest (not timeout) with cycles == required_cycles.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco

from cfgdp_jax.runtime import filtered_stdout
from cfgdp_jax.sim.env import Env, finish_step, yaw_quat
from cfgdp_jax.sim.ik import wrap_angle
from cfgdp_jax.tasks.screw import scene
from cfgdp_jax.tasks.screw.spec import PHASE_INDEX, PHASES  # noqa: F401 (PHASES: the env's names too)

with filtered_stdout():  # mjx's notice that its optional Warp back-end is absent (runtime.MJX_NOTICE)
    from mujoco import mjx

COUNT_ANGLE = math.radians(45.0)  # a tighten stroke counts once it passes this (rad)
REARM_ANGLE = math.radians(45.0)  # the counter re-arms once the wrench comes back this much
GRASP_DIST = 0.02  # m, grip site to handle site for the grasp to engage
SLIP_DIST = 0.04  # m, a grasped handle slips out of the hand beyond this distance
HAND_CLOSED_FRAC = 0.6  # hand joint above this fraction of its range = closed
HAND_OPEN_FRAC = 0.3  # below = open (releases the grasp)
REST_SPEED = 0.10  # m/s, grip site speed under which the hand counts as resting



class EnvParams(NamedTuple):
    """Per-episode task settings (traced, so they can differ across vmapped envs)."""

    required_cycles: jax.Array  # int32, K
    max_steps: jax.Array  # int32, timeout in control steps
    rest_steps: jax.Array  # int32, control steps of rest in the end-zone that end the episode
    hold_steps: jax.Array  # int32, the clock perturbation's length (0: none; sim.hold_steps)
    hold_at: jax.Array  # int32, when it starts: 0 at the grasp, k once cycle k is counted
    arm_speed: jax.Array  # f32, fraction of the way the joint targets move a step (1: as commanded)


class TaskState(NamedTuple):
    bolt_angle: jax.Array  # f32, rad, accumulated tightening
    wrench_angle: jax.Array  # f32, rad, wrench angle (0 at reset, tightening positive)
    grasp_offset: jax.Array  # f32, rad, wrench angle minus grip-site angle, fixed at the grasp
    stroke_low: jax.Array  # f32, rad, low point of the current tighten stroke (while armed)
    stroke_high: jax.Array  # f32, rad, high point since the last count (while disarmed)
    armed: jax.Array  # bool
    cycles: jax.Array  # int32
    grasped: jax.Array  # bool
    ever_grasped: jax.Array  # bool
    rest_count: jax.Array  # int32, consecutive resting control steps
    grip_prev: jax.Array  # f32[3], grip site position at the previous control step (m)
    in_end_zone: jax.Array  # bool
    phase: jax.Array  # int32, index into PHASES
    done: jax.Array  # bool
    success: jax.Array  # bool
    hold_left: jax.Array  # int32, control steps the arm is still held for (clock perturbation)
    hold_done: jax.Array  # bool, the perturbation has started (it happens once)


class EnvState(NamedTuple):
    data: mjx.Data
    task: TaskState
    timestep: jax.Array  # int32, S_t: control steps since reset
    pose: jax.Array  # f32[3]: workpiece x (m), y (m), yaw (rad)
    params: EnvParams


def sink_per_rad(sim_cfg) -> float:
    """m of bolt sink per rad of tightening (sim.bolt_sink_mm per 60 deg; scene.SINK_PER_RAD by default)."""
    return float(sim_cfg.bolt_sink_mm) / 1000.0 / (math.pi / 3)


def bolt_mocap(pose, bolt_angle, sink: float = scene.SINK_PER_RAD):
    """Bolt mocap (pos f32[3], quat f32[4]) for workpiece `pose` and accumulated `bolt_angle`,
    sunk `sink` m per rad (sink_per_rad)."""
    pos = jnp.stack([pose[0], pose[1], jnp.float32(scene.WORKPIECE_Z) - sink * bolt_angle])
    return pos, yaw_quat(pose[2] - bolt_angle)


def mocap_for(pose, wrench, bolt, nmocap: int = 3, sink: float = scene.SINK_PER_RAD):
    """mocap_pos [nmocap, 3], mocap_quat [nmocap, 4] for workpiece `pose` (x, y, yaw), wrench
    and bolt angles: the whole scene state beside qpos (also used to replay recorded states)."""
    pose = jnp.asarray(pose, jnp.float32)
    wp = jnp.stack([pose[0], pose[1], jnp.float32(scene.WORKPIECE_Z)])
    bpos, bquat = bolt_mocap(pose, jnp.asarray(bolt, jnp.float32), sink)
    mpos = jnp.zeros((nmocap, 3), jnp.float32).at[scene.MOCAP_WORKPIECE].set(wp)
    mpos = mpos.at[scene.MOCAP_WRENCH].set(wp).at[scene.MOCAP_BOLT].set(bpos)
    mquat = jnp.zeros((nmocap, 4), jnp.float32).at[scene.MOCAP_WORKPIECE].set(yaw_quat(pose[2]))
    mquat = mquat.at[scene.MOCAP_WRENCH].set(yaw_quat(pose[2] - wrench)).at[scene.MOCAP_BOLT].set(bquat)
    return mpos, mquat


def make_env(sim_cfg) -> Env:
    """Build the MuJoCo / MJX models for `sim_cfg` and the env's pure functions."""
    sim_cfg.validate()
    m = scene.load_model(sim_cfg)
    # this process's device: mjx's default, jax.devices()[0], is process 0's in a multi-process run
    device = jax.local_devices()[0]
    mx = mjx.put_model(m, device=device)
    grip_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "grip")
    ctrl_lo = jnp.asarray(m.actuator_ctrlrange[:, 0], jnp.float32)
    ctrl_hi = jnp.asarray(m.actuator_ctrlrange[:, 1], jnp.float32)
    home = jnp.asarray(scene.HOME_QPOS, jnp.float32)
    sink = sink_per_rad(sim_cfg)
    zone_lo = jnp.asarray([scene.END_ZONE_CENTER[0] - scene.END_ZONE_HALF[0],
                           scene.END_ZONE_CENTER[1] - scene.END_ZONE_HALF[1], scene.TABLE_Z], jnp.float32)
    zone_hi = jnp.asarray([scene.END_ZONE_CENTER[0] + scene.END_ZONE_HALF[0],
                           scene.END_ZONE_CENTER[1] + scene.END_ZONE_HALF[1],
                           scene.TABLE_Z + 2 * scene.END_ZONE_HALF[2]], jnp.float32)
    if m.nq != 7 or m.nmocap != 3:
        raise ValueError(f"scene: expected nq=7 and 3 mocap bodies, got nq={m.nq}, nmocap={m.nmocap}")
    hand_closed = HAND_CLOSED_FRAC * scene.HAND_CLOSED
    hand_open = HAND_OPEN_FRAC * scene.HAND_CLOSED
    default_params = EnvParams(jnp.int32(sim_cfg.cycles), jnp.int32(sim_cfg.max_steps),
                               jnp.int32(sim_cfg.rest_steps), jnp.int32(sim_cfg.hold_steps),
                               jnp.int32(sim_cfg.hold_at), jnp.float32(sim_cfg.arm_speed))
    xy_r = float(sim_cfg.workpiece_xy_range)
    yaw_r = math.radians(sim_cfg.workpiece_yaw_range_deg)

    def sample_pose(key):
        u = jax.random.uniform(key, (3,), jnp.float32, -1.0, 1.0)
        return jnp.stack([scene.WORKPIECE_NOMINAL[0] + xy_r * u[0],
                          scene.WORKPIECE_NOMINAL[1] + xy_r * u[1], yaw_r * u[2]])

    def grip_angle(pose, grip):
        """Wrench angle (rad) that would put the handle direction through the grip site."""
        phi = jnp.arctan2(grip[1] - pose[1], grip[0] - pose[0])
        return pose[2] + scene.HANDLE_PHI0 - phi

    def handle_pos(pose, wrench):
        phi = pose[2] + scene.HANDLE_PHI0 - wrench
        return jnp.stack([pose[0] + scene.HANDLE_RADIUS * jnp.cos(phi), pose[1] + scene.HANDLE_RADIUS * jnp.sin(phi),
                          jnp.float32(scene.WORKPIECE_Z + scene.HANDLE_Z)])

    def reset_to(pose, params=None):
        params = default_params if params is None else params
        pose = jnp.asarray(pose, jnp.float32)
        d = mjx.make_data(mx, device=device)
        f0, b0, i0 = jnp.float32(0.0), jnp.bool_(False), jnp.int32(0)
        mpos, mquat = mocap_for(pose, f0, f0, m.nmocap, sink)
        d = d.replace(qpos=d.qpos.at[:7].set(home), ctrl=home, mocap_pos=mpos, mocap_quat=mquat)
        d = mjx.forward(mx, d)
        task = TaskState(bolt_angle=f0, wrench_angle=f0, grasp_offset=f0, stroke_low=f0, stroke_high=f0,
                         armed=jnp.bool_(True), cycles=i0, grasped=b0, ever_grasped=b0, rest_count=i0,
                         grip_prev=d.site_xpos[grip_id], in_end_zone=b0,
                         phase=jnp.int32(PHASE_INDEX["reach"]), done=b0, success=b0,
                         hold_left=i0, hold_done=b0)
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
        d = d.replace(site_xpos=mjx.kinematics(mx, d).site_xpos)  # sites at the new qpos
        tk, pose = state.task, state.pose
        grip = d.site_xpos[grip_id]
        hq = d.qpos[6]
        # kinematic wrench: follows the grip site's angle while grasped (unwrapped, no jumps)
        target = grip_angle(pose, grip) + tk.grasp_offset
        w_follow = tk.wrench_angle + wrap_angle(target - tk.wrench_angle)
        w = jnp.where(tk.grasped, w_follow, tk.wrench_angle)
        slip = jnp.linalg.norm(grip - handle_pos(pose, w)) > SLIP_DIST
        dist = jnp.linalg.norm(grip - handle_pos(pose, tk.wrench_angle))
        engage = ~tk.grasped & (hq > hand_closed) & (dist < GRASP_DIST)
        grasped = jnp.where(tk.grasped, (hq >= hand_open) & ~slip, engage)
        offset = jnp.where(engage, tk.wrench_angle - grip_angle(pose, grip), tk.grasp_offset)
        ever = tk.ever_grasped | grasped
        # ratchet: the bolt turns only with tightening wrench motion
        bolt = tk.bolt_angle + jnp.maximum(0.0, w - tk.wrench_angle)
        # cycle counter with hysteresis
        low = jnp.minimum(tk.stroke_low, w)
        count = tk.armed & (w - low >= COUNT_ANGLE)
        high = jnp.where(count, w, jnp.maximum(tk.stroke_high, w))
        rearm = ~tk.armed & (high - w >= REARM_ANGLE)
        armed = jnp.where(tk.armed, ~count, rearm)
        low = jnp.where(rearm, w, low)
        cycles = tk.cycles + count.astype(jnp.int32)
        # end-zone, rest, termination
        in_zone = jnp.all((grip >= zone_lo) & (grip <= zone_hi))
        speed = jnp.linalg.norm(grip - tk.grip_prev) * sim_cfg.control_hz
        resting = in_zone & ~grasped & (speed < REST_SPEED)
        rest_count = jnp.where(resting, tk.rest_count + 1, 0)
        t = state.timestep + 1
        by_rest = rest_count >= p.rest_steps
        done = by_rest | (t >= p.max_steps)
        success = by_rest & (cycles == p.required_cycles)
        phase = jnp.where(done, PHASE_INDEX["done"],
                          jnp.where(grasped, PHASE_INDEX["screw"],
                                    jnp.where(ever & in_zone, PHASE_INDEX["rest"],
                                              jnp.where(ever, PHASE_INDEX["retract"], PHASE_INDEX["reach"]))))
        mpos, mquat = mocap_for(pose, w, bolt, m.nmocap, sink)
        d = d.replace(mocap_pos=mpos, mocap_quat=mquat)
        # the clock perturbation starts once: at the grasp (hold_at 0, no cycle yet) or as cycle
        # hold_at is counted
        start = ((p.hold_at == 0) & engage & (tk.cycles == 0)) | ((p.hold_at >= 1) & count & (cycles == p.hold_at))
        start = start & ~tk.hold_done & (p.hold_steps > 0)
        task = TaskState(bolt, w, offset, low, high, armed, cycles, grasped, ever, rest_count, grip, in_zone,
                         phase.astype(jnp.int32), done, success, jnp.where(start, p.hold_steps, 0),
                         tk.hold_done | start)
        new = EnvState(d, task, t, pose, p)
        return finish_step(state, new, PHASE_INDEX["done"])  # the clock perturbation's hold, done's freeze

    def observe(state: EnvState) -> dict:
        d, tk = state.data, state.task
        return {"qpos": d.qpos[:7], "qvel": d.qvel[:7], "timestep": state.timestep, "cycles": tk.cycles,
                "bolt_angle": tk.bolt_angle, "grasped": tk.grasped, "in_end_zone": tk.in_end_zone,
                "phase": tk.phase, "done": tk.done, "success": tk.success, "wrench_angle": tk.wrench_angle,
                "rested": tk.rest_count >= state.params.rest_steps}

    def render_inputs(state: EnvState) -> dict:
        d = state.data
        return {"qpos": d.qpos, "mocap_pos": d.mocap_pos, "mocap_quat": d.mocap_quat}

    return Env(sim_cfg, m, mx, default_params, reset, reset_to, step, observe, render_inputs, sample_pose)
