"""The scripted expert in JAX: a per-episode plan of timed segments -> 7-D joint targets.

`plan_demo(sim_cfg, pose, key)` draws the episode's randomness (speed factor f ~ U[1-s, 1+s],
pauses of 0..max_pause_steps control steps between phases, and an end position inside the
end-zone) and lays out the segments (nominal durations in control steps, each multiplied by
f; settles are fixed) of `sim_cfg.task_variant` (VARIANTS):

    paper (default)                                   aliased_start / legacy
    reach     joint-space move from HOME to the       reach    to 8 cm above the handle  REACH
              approach point: on the handle's axis
              10 cm beyond the grasp point (3 cm
              beyond the handle's tip), 1 cm up
    2 pauses  at the approach point                   pause, descend straight down,    DESCEND
    approach  slide on along the handle to it                pause
    close     close the grip                                                              CLOSE
    pause, settle (hold SETTLE_STEPS, paper and aliased_start; 0 in legacy)
    K x       tighten: wrench 0 -> +STROKE along the handle's arc                         STROKE
              return:  wrench +STROKE -> 0                                                STROKE
              settle:  hold SETTLE_STEPS (0 in legacy)
              (sim.final_return=false: the last cycle is its tighten stroke and a settle at
              +STROKE; the hand releases and lifts there)
    open      open the grip                           open, pause                         OPEN
    lift      straight up 10 cm, 2 pauses             lift, pause                         LIFT
    move      joint-space move to the end position (4 cm above the end-zone)              MOVE
    rest      hold (until the env reports done)

Why (docs/sim.md, "Task variants"): only the cycle count should be aliased. The settles make
every tighten stroke start from the same settled state (without them the second stroke began
while the arm still lagged the return stroke: 1.2 deg of wrench, 0.02 rad of joint angle, so
its first frames told it from the first stroke); the `paper` stroke of 60.07 deg turns the
bolt by 60.0 deg (tracking lag), so the 6-fold hex looks the same in every stroke (62 deg left
it 1.8 deg further per stroke). In `paper` the way in (along the handle's axis, at handle
height) and the way out (straight up) never share a pose with the hand open, and there is no
pause at the handle with the hand open; in `aliased_start` and `legacy` the hover above the
handle before the grasp and the one after the release look alike. `legacy` is the earlier
task bit for bit (zero-length settles change nothing).

`sim.final_return=false` ends the last cycle at the top of its tighten stroke: with K = 1 it is
the control with nothing to count. With the return (the default) even K = 1 has two look-alike
decision states, the settled grasp before the stroke (go on: tighten) and the settled grasp
after the return (release), the same pose with the same hex by design; without it the release
happens with the wrench at +60 deg, a pose no other decision shares.

Inside a segment the progress is smoothed with (1 - cos(pi s)) / 2, so every segment starts
and ends at rest. Cartesian targets go through the analytic IK (sim/ik.py) with
upper_arm_roll held at 0; the hand axis points down and its z axis along the handle towards
the bolt. `demo_action(plan, t)` gives the 7 absolute joint targets at control step t; both
are pure and vmap over episodes.

Timing (docs/sim.md): the reach phase A = (REACH + DESCEND + CLOSE) f + three pauses
(+ a settle) = 31 f + 0..9 (+ 4) steps and a cycle C = 2 STROKE f (+ a settle) = 28 f (+ 4)
steps, so A < 3.5 C holds at +-10 %
speed spread (the cycle-end distributions stay apart) while A ~ C at +-20 % (they may touch:
the setting that measures how much timing variance CFG-DP tolerates).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cfgdp_jax.sim.env import Demo
from cfgdp_jax.sim.ik import arm_ik
from cfgdp_jax.tasks.screw import scene

REACH, DESCEND, CLOSE, STROKE, OPEN, LIFT, MOVE = 18.0, 8.0, 5.0, 14.0, 4.0, 7.0, 18.0
STROKE_ANGLE = math.radians(62.0)  # commanded stroke of `legacy` (a little over 60 deg)
PAPER_STROKE_DEG = 60.07  # commanded stroke of `paper`: the bolt turns 60.0 deg a stroke (lag)
SETTLE_STEPS = 4  # control steps of hold after every return stroke (`paper`, `aliased_start`)
PRE_GRASP_HEIGHT = 0.08  # m above the handle before descending (approach "above")
APPROACH_OUT = 0.10  # m beyond the grasp point along the handle (approach "handle") ...
APPROACH_UP = 0.01  # m ... and this much above it
# sim.task_variant -> (approach, settle steps, commanded stroke in deg); see the module doc
VARIANTS = {
    "paper": ("handle", SETTLE_STEPS, PAPER_STROKE_DEG),
    "aliased_start": ("above", SETTLE_STEPS, PAPER_STROKE_DEG),
    "legacy": ("above", 0, 62.0),
}
LIFT_HEIGHT = 0.10  # m
END_HEIGHT = 0.04  # m above the table for the grip site at rest
END_MARGIN = 0.02  # m, end positions are drawn this far inside the end-zone's edges
NUM_PAUSES = 5

MODE_JOINT, MODE_LINE, MODE_ARC = 0, 1, 2


class DemoPlan(NamedTuple):
    """Segments of one demo (leading axis NSEG = 11 + 3K, 10 + 3K without the final return);
    all float32 unless noted."""

    seg_end: jax.Array  # [NSEG] cumulative end time (control steps)
    seg_dur: jax.Array  # [NSEG] duration (control steps, may be 0 for pauses)
    mode: jax.Array  # [NSEG] int32: MODE_JOINT / MODE_LINE / MODE_ARC
    qa: jax.Array  # [NSEG, 6] joint targets (MODE_JOINT) from ...
    qb: jax.Array  # [NSEG, 6] ... to
    pa: jax.Array  # [NSEG, 3] grip site position (MODE_LINE) from ...
    pb: jax.Array  # [NSEG, 3] ... to
    yaw: jax.Array  # [NSEG] hand yaw (MODE_LINE)
    wa: jax.Array  # [NSEG] wrench angle (MODE_ARC) from ...
    wb: jax.Array  # [NSEG] ... to
    ha: jax.Array  # [NSEG] hand joint from ...
    hb: jax.Array  # [NSEG] ... to
    pose: jax.Array  # [3] workpiece x, y, yaw
    speed: jax.Array  # [] speed factor f


def handle_grip_pose(pose, wrench_angle):
    """World position [..., 3] of the handle grip site and the hand yaw (towards the bolt)."""
    phi = pose[..., 2] + scene.HANDLE_PHI0 - wrench_angle  # handle direction (world yaw)
    x = pose[..., 0] + scene.HANDLE_RADIUS * jnp.cos(phi)
    y = pose[..., 1] + scene.HANDLE_RADIUS * jnp.sin(phi)
    z = jnp.full_like(x, scene.WORKPIECE_Z + scene.HANDLE_Z)
    return jnp.stack([x, y, z], -1), phi + jnp.pi


def variant_settings(sim_cfg) -> tuple[str, float, float]:
    """(approach, settle steps, commanded stroke in rad) of `sim_cfg.task_variant`."""
    try:
        approach, settle, stroke_deg = VARIANTS[sim_cfg.task_variant]
    except KeyError:
        raise ValueError(f"sim.task_variant={sim_cfg.task_variant!r}: choose from "
                         f"{', '.join(VARIANTS)}") from None
    return approach, float(settle), math.radians(stroke_deg)


def plan_demo(sim_cfg, pose, key) -> DemoPlan:
    """The plan for workpiece `pose` (f32[3]) from `key`; K = sim_cfg.cycles (static)."""
    K = int(sim_cfg.cycles)
    approach, settle, stroke = variant_settings(sim_cfg)
    k_speed, k_pause, k_end = jax.random.split(key, 3)
    s = float(sim_cfg.speed_spread)
    f = jax.random.uniform(k_speed, (), jnp.float32, 1.0 - s, 1.0 + s)
    pauses = jax.random.randint(k_pause, (NUM_PAUSES,), 0, sim_cfg.max_pause_steps + 1).astype(jnp.float32)
    u = jax.random.uniform(k_end, (2,), jnp.float32, -1.0, 1.0)
    # the timing spread between cycles (sim.cycle_speed_spread, sim.cycle_pause_steps): from a
    # key of its own, so the draws above are those of a plan without it
    k_cyc_speed, k_cyc_pause = jax.random.split(jax.random.fold_in(key, 1), 2)
    c = float(sim_cfg.cycle_speed_spread)
    g = jax.random.uniform(k_cyc_speed, (K,), jnp.float32, 1.0 - c, 1.0 + c) if c > 0 else jnp.ones(K, jnp.float32)
    between = (jax.random.randint(k_cyc_pause, (K,), 0, sim_cfg.cycle_pause_steps + 1).astype(jnp.float32)
               if sim_cfg.cycle_pause_steps > 0 else jnp.zeros(K, jnp.float32))
    end = jnp.stack([scene.END_ZONE_CENTER[0] + u[0] * (scene.END_ZONE_HALF[0] - END_MARGIN),
                     scene.END_ZONE_CENTER[1] + u[1] * (scene.END_ZONE_HALF[1] - END_MARGIN),
                     jnp.float32(scene.TABLE_Z + END_HEIGHT)])

    home = jnp.asarray(scene.HOME_QPOS[:6], jnp.float32)
    grasp, gyaw = handle_grip_pose(pose, jnp.float32(0.0))
    up = jnp.asarray([0.0, 0.0, 1.0], jnp.float32)
    if approach == "above":
        pre = grasp + PRE_GRASP_HEIGHT * up
    else:  # beyond the handle's tip, on its axis: the hand slides on along the handle
        out = -jnp.stack([jnp.cos(gyaw), jnp.sin(gyaw), jnp.float32(0.0)])  # away from the bolt
        pre = grasp + APPROACH_OUT * out + APPROACH_UP * up
    q_pre = arm_ik(pre, gyaw)
    q_end = arm_ik(end, gyaw)
    z3, z6 = jnp.zeros(3, jnp.float32), jnp.zeros(6, jnp.float32)
    hc, ho = jnp.float32(scene.HAND_CLOSED), jnp.float32(scene.HAND_OPEN)
    w1 = jnp.float32(stroke)
    w0 = jnp.float32(0.0)
    hold = jnp.float32(settle)

    # (duration, mode, qa, qb, pa, pb, wa, wb, ha, hb)
    if approach == "above":
        segs = [
            (REACH * f, MODE_JOINT, home, q_pre, z3, z3, w0, w0, ho, ho),
            (pauses[0], MODE_JOINT, q_pre, q_pre, z3, z3, w0, w0, ho, ho),
            (DESCEND * f, MODE_LINE, z6, z6, pre, grasp, w0, w0, ho, ho),
            (pauses[1], MODE_LINE, z6, z6, grasp, grasp, w0, w0, ho, ho),
        ]
    else:  # no pause at the handle with the hand open: that pose is the release's
        segs = [
            (REACH * f, MODE_JOINT, home, q_pre, z3, z3, w0, w0, ho, ho),
            (pauses[0], MODE_JOINT, q_pre, q_pre, z3, z3, w0, w0, ho, ho),
            (pauses[1], MODE_JOINT, q_pre, q_pre, z3, z3, w0, w0, ho, ho),
            (DESCEND * f, MODE_LINE, z6, z6, pre, grasp, w0, w0, ho, ho),
        ]
    segs.append((CLOSE * f, MODE_LINE, z6, z6, grasp, grasp, w0, w0, ho, hc))
    for k in range(K):
        if k == 0:
            segs.append((pauses[2], MODE_ARC, z6, z6, z3, z3, w0, w0, hc, hc))
            # settle (0: none), lengthened by the pause before cycle 1 of sim.cycle_pause_steps
            segs.append((hold + between[0], MODE_ARC, z6, z6, z3, z3, w0, w0, hc, hc))
        fk = f * g[k] if c > 0 else f  # this cycle's speed
        segs.append((STROKE * fk, MODE_ARC, z6, z6, z3, z3, w0, w1, hc, hc))
        if k < K - 1 or sim_cfg.final_return:
            segs.append((STROKE * fk, MODE_ARC, z6, z6, z3, z3, w1, w0, hc, hc))
            # settle (0: none), and before the next cycle the pause of sim.cycle_pause_steps
            segs.append((hold + between[k + 1] if k < K - 1 else hold, MODE_ARC, z6, z6, z3, z3, w0, w0, hc, hc))
        else:  # no return: settle at the top of the last stroke, release there
            segs.append((hold, MODE_ARC, z6, z6, z3, z3, w1, w1, hc, hc))
    n_grasped = len(segs)  # the segments from here on are the release's and the retreat's
    # where the hand lets go: the grasp point, or the top of the last stroke (final_return off)
    grip, ryaw = handle_grip_pose(pose, w0 if sim_cfg.final_return else w1)
    lift = grip + LIFT_HEIGHT * up
    q_lift = arm_ik(lift, ryaw)
    if approach == "above":
        segs += [
            (OPEN * f, MODE_LINE, z6, z6, grip, grip, w0, w0, hc, ho),
            (pauses[3], MODE_LINE, z6, z6, grip, grip, w0, w0, ho, ho),
            (LIFT * f, MODE_LINE, z6, z6, grip, lift, w0, w0, ho, ho),
            (pauses[4], MODE_JOINT, q_lift, q_lift, z3, z3, w0, w0, ho, ho),
        ]
    else:  # lift straight up as soon as the hand is open; pause above the handle
        segs += [
            (OPEN * f, MODE_LINE, z6, z6, grip, grip, w0, w0, hc, ho),
            (LIFT * f, MODE_LINE, z6, z6, grip, lift, w0, w0, ho, ho),
            (pauses[3], MODE_JOINT, q_lift, q_lift, z3, z3, w0, w0, ho, ho),
            (pauses[4], MODE_JOINT, q_lift, q_lift, z3, z3, w0, w0, ho, ho),
        ]
    segs += [
        (MOVE * f, MODE_JOINT, q_lift, q_end, z3, z3, w0, w0, ho, ho),
        (jnp.float32(1e6), MODE_JOINT, q_end, q_end, z3, z3, w0, w0, ho, ho),  # rest
    ]
    col = lambda i, dt=jnp.float32: jnp.stack([jnp.asarray(sg[i], dt) for sg in segs])  # noqa: E731
    dur = col(0)
    yaw = jnp.where(jnp.arange(len(segs)) < n_grasped, gyaw, ryaw).astype(jnp.float32)
    return DemoPlan(seg_end=jnp.cumsum(dur), seg_dur=dur, mode=col(1, jnp.int32), qa=col(2), qb=col(3),
                    pa=col(4), pb=col(5), yaw=yaw, wa=col(6), wb=col(7), ha=col(8), hb=col(9),
                    pose=jnp.asarray(pose, jnp.float32), speed=f)


def demo_action(plan: DemoPlan, t) -> jax.Array:
    """The 7 absolute joint targets float32[7] at control step `t` (int or float)."""
    t = jnp.asarray(t, jnp.float32)
    i = jnp.minimum(jnp.searchsorted(plan.seg_end, t, side="right"), plan.seg_end.shape[0] - 1)
    dur = plan.seg_dur[i]
    start = plan.seg_end[i] - dur
    s = jnp.clip((t - start) / jnp.maximum(dur, 1e-6), 0.0, 1.0)
    u = 0.5 - 0.5 * jnp.cos(jnp.pi * s)
    q_joint = plan.qa[i] + u * (plan.qb[i] - plan.qa[i])
    q_line = arm_ik(plan.pa[i] + u * (plan.pb[i] - plan.pa[i]), plan.yaw[i])
    p_arc, yaw_arc = handle_grip_pose(plan.pose, plan.wa[i] + u * (plan.wb[i] - plan.wa[i]))
    q_arc = arm_ik(p_arc, yaw_arc)
    mode = plan.mode[i]
    q = jnp.where(mode == MODE_JOINT, q_joint, jnp.where(mode == MODE_LINE, q_line, q_arc))
    hand = plan.ha[i] + u * (plan.hb[i] - plan.ha[i])
    return jnp.concatenate([q, hand[None]]).astype(jnp.float32)


def max_demo_steps(sim_cfg) -> int:
    """An upper bound on a scripted episode's length (control steps) at the slowest speed."""
    K = int(sim_cfg.cycles)
    nominal = REACH + DESCEND + CLOSE + 2 * STROKE * K + OPEN + LIFT + MOVE
    nominal += 2 * STROKE * K * sim_cfg.cycle_speed_spread  # a cycle's own factor, at its slowest
    return int(math.ceil(nominal * (1 + sim_cfg.speed_spread) + NUM_PAUSES * sim_cfg.max_pause_steps
                         + K * sim_cfg.cycle_pause_steps
                         + (K + 1) * variant_settings(sim_cfg)[1] + sim_cfg.rest_steps + 15))


@functools.lru_cache(maxsize=16)
def make_demo(sim_cfg) -> Demo:
    """The scripted expert for `sim_cfg` (cached, so compiled rollouts are reused)."""
    return Demo(plan=functools.partial(plan_demo, sim_cfg), action=demo_action)
