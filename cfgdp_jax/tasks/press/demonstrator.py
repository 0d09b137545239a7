"""The scripted expert of the press task: a plan of timed segments -> 7-D joint targets.

`make_demo(sim_cfg)` is the Demo pair (plan, action) that sim/scripted.py runs. `plan_demo(sim_cfg, pose, key)` draws the speed factor
f ~ U[1-s, 1+s], K + 1 pauses of 0..max_pause_steps and an end position in the end-zone, and
lays out (nominal durations in control steps times f; holds and settles are fixed):

    reach     joint-space move from HOME to the hover point (the finger tips HOVER above the
              cap's top, on the button's axis), closing the hand on the way
    pause, settle (hold SETTLE_STEPS)                   <- decision state 0
    K x       down: straight down to OVERSHOOT below the cap's fully pressed top  DOWN
              hold at the bottom HOLD_STEPS
              up:   straight up to the hover point                                 UP
              pause, settle                             <- decision state k (k presses)
    move      joint-space move to the end position (4 cm above the end-zone), opening the hand
    rest      hold (until the env reports done)

The K + 1 decision states (press again, or retract) are the settled hover: the same joint
targets (bit for bit: every hover segment is the same straight-line point), the arm at rest
after the settle, the cap back up at its rest height (the kinematic button, scene.py). The
hand points down with its z axis at the plate's yaw + 90 deg. Progress inside a segment is
(1 - cos(pi s)) / 2, so every segment starts and ends at rest; straight-line segments go
through the analytic IK (sim/ik.py, upper_arm_roll held at 0).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from typing import NamedTuple

from cfgdp_jax.sim import robot
from cfgdp_jax.sim.env import Demo
from cfgdp_jax.sim.ik import arm_ik
from cfgdp_jax.tasks.press import scene

REACH, DOWN, UP, MOVE = 18.0, 6.0, 6.0, 18.0  # nominal control steps of the segments
SETTLE_STEPS = 8  # control steps of hold at every hover (not scaled by f; docs/press.md says why 8)
HOLD_STEPS = 2  # control steps held at the bottom of a press (not scaled by f)
END_HEIGHT = 0.04  # m above the table for the grip site at rest
END_MARGIN = 0.02  # m, end positions are drawn this far inside the end-zone's edges
HOVER = 0.05  # m, finger tips above the cap's rest top at the hover point
OVERSHOOT = 0.003  # m, the down stroke's target below the fully pressed cap top (tracking lag)
MODE_JOINT, MODE_LINE = 0, 1


class PressPlan(NamedTuple):
    """Segments of one demo (leading axis NSEG = 5 + 5K); float32 unless noted."""

    seg_end: jax.Array  # [NSEG] cumulative end time (control steps)
    seg_dur: jax.Array  # [NSEG] duration (control steps, 0 for an empty pause)
    mode: jax.Array  # [NSEG] int32: MODE_JOINT / MODE_LINE
    qa: jax.Array  # [NSEG, 6] joint targets (MODE_JOINT) from ...
    qb: jax.Array  # [NSEG, 6] ... to
    pa: jax.Array  # [NSEG, 3] grip site position (MODE_LINE) from ...
    pb: jax.Array  # [NSEG, 3] ... to
    ha: jax.Array  # [NSEG] hand joint from ...
    hb: jax.Array  # [NSEG] ... to
    yaw: jax.Array  # [] hand yaw (rad)
    pose: jax.Array  # [3] plate x, y, yaw
    speed: jax.Array  # [] speed factor f


def plan_demo(sim_cfg, pose, key) -> PressPlan:
    """The plan for plate `pose` (f32[3]) from `key`; K = sim_cfg.cycles (static)."""
    K = int(sim_cfg.cycles)
    k_speed, k_pause, k_end = jax.random.split(key, 3)
    s = float(sim_cfg.speed_spread)
    f = jax.random.uniform(k_speed, (), jnp.float32, 1.0 - s, 1.0 + s)
    pauses = jax.random.randint(k_pause, (K + 1,), 0, sim_cfg.max_pause_steps + 1).astype(jnp.float32)
    u = jax.random.uniform(k_end, (2,), jnp.float32, -1.0, 1.0)
    end = jnp.stack([scene.END_ZONE_CENTER[0] + u[0] * (scene.END_ZONE_HALF[0] - END_MARGIN),
                     scene.END_ZONE_CENTER[1] + u[1] * (scene.END_ZONE_HALF[1] - END_MARGIN),
                     jnp.float32(robot.TABLE_Z + END_HEIGHT)])
    pose = jnp.asarray(pose, jnp.float32)
    yaw = pose[2] + jnp.float32(math.pi / 2)
    # grip-site targets: the finger tips are PRESS_TIP below the grip site with the hand down
    grip_z = lambda tip_z: jnp.float32(tip_z + scene.PRESS_TIP)  # noqa: E731
    hover = jnp.stack([pose[0], pose[1], grip_z(scene.CAP_TOP_REST + HOVER)])
    bottom = jnp.stack([pose[0], pose[1], grip_z(scene.CAP_TOP_REST - scene.TRAVEL - OVERSHOOT)])
    home = jnp.asarray(robot.HOME_QPOS[:6], jnp.float32)
    q_hover = arm_ik(hover, yaw)
    q_end = arm_ik(end, yaw)
    z3, z6 = jnp.zeros(3, jnp.float32), jnp.zeros(6, jnp.float32)
    hc, ho = jnp.float32(robot.HAND_CLOSED), jnp.float32(robot.HAND_OPEN)
    settle, hold = jnp.float32(SETTLE_STEPS), jnp.float32(HOLD_STEPS)

    # (duration, mode, qa, qb, pa, pb, ha, hb)
    at_hover = lambda dur: (dur, MODE_LINE, z6, z6, hover, hover, hc, hc)  # noqa: E731
    segs = [(REACH * f, MODE_JOINT, home, q_hover, z3, z3, ho, hc), at_hover(pauses[0]), at_hover(settle)]
    for k in range(K):
        segs += [
            (DOWN * f, MODE_LINE, z6, z6, hover, bottom, hc, hc),
            (hold, MODE_LINE, z6, z6, bottom, bottom, hc, hc),
            (UP * f, MODE_LINE, z6, z6, bottom, hover, hc, hc),
            at_hover(pauses[k + 1]),
            at_hover(settle),
        ]
    segs += [
        (MOVE * f, MODE_JOINT, q_hover, q_end, z3, z3, hc, ho),
        (jnp.float32(1e6), MODE_JOINT, q_end, q_end, z3, z3, ho, ho),  # rest
    ]
    col = lambda i, dt=jnp.float32: jnp.stack([jnp.asarray(sg[i], dt) for sg in segs])  # noqa: E731
    dur = col(0)
    return PressPlan(seg_end=jnp.cumsum(dur), seg_dur=dur, mode=col(1, jnp.int32), qa=col(2), qb=col(3),
                     pa=col(4), pb=col(5), ha=col(6), hb=col(7), yaw=yaw, pose=pose, speed=f)


def demo_action(plan: PressPlan, t) -> jax.Array:
    """The 7 absolute joint targets float32[7] at control step `t` (int or float)."""
    t = jnp.asarray(t, jnp.float32)
    i = jnp.minimum(jnp.searchsorted(plan.seg_end, t, side="right"), plan.seg_end.shape[0] - 1)
    dur = plan.seg_dur[i]
    s = jnp.clip((t - (plan.seg_end[i] - dur)) / jnp.maximum(dur, 1e-6), 0.0, 1.0)
    u = 0.5 - 0.5 * jnp.cos(jnp.pi * s)
    q_joint = plan.qa[i] + u * (plan.qb[i] - plan.qa[i])
    q_line = arm_ik(plan.pa[i] + u * (plan.pb[i] - plan.pa[i]), plan.yaw)
    q = jnp.where(plan.mode[i] == MODE_JOINT, q_joint, q_line)
    hand = plan.ha[i] + u * (plan.hb[i] - plan.ha[i])
    return jnp.concatenate([q, hand[None]]).astype(jnp.float32)


def max_demo_steps(sim_cfg) -> int:
    """An upper bound on a scripted episode's length (control steps) at the slowest speed."""
    K = int(sim_cfg.cycles)
    nominal = REACH + K * (DOWN + UP) + MOVE
    return int(math.ceil(nominal * (1 + sim_cfg.speed_spread) + (K + 1) * (sim_cfg.max_pause_steps + SETTLE_STEPS)
                         + K * HOLD_STEPS + sim_cfg.rest_steps + 15))


@functools.lru_cache(maxsize=16)
def make_demo(sim_cfg) -> Demo:
    """The scripted expert for `sim_cfg` (cached, so compiled rollouts are reused)."""
    return Demo(plan=functools.partial(plan_demo, sim_cfg), action=demo_action)
