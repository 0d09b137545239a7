"""Analytic inverse kinematics of the right arm for a hand pointing straight down.

Kinematic chain (sim/robot.py): shoulder_yaw about world z at robot.SHOULDER, then shoulder_pitch,
elbow and wrist_pitch about parallel axes normal to the arm plane (positive = downwards),
upper_arm_roll about the upper arm (held at 0 by the demonstrator, which makes the arm planar),
wrist_roll about the hand axis. With the hand pointing down (-z) the wrist is L_HAND above the
grip site, so shoulder_yaw places the arm plane through the target, shoulder_pitch / elbow
solve a planar two-link problem for the wrist point (elbow-down branch, elbow < 0),
wrist_pitch = pi/2 - shoulder_pitch - elbow points the hand down, and
wrist_roll = shoulder_yaw - hand_yaw turns the hand's z axis (finger-closing normal; the
wrist camera looks along it) to the world yaw `hand_yaw`. Targets out of reach are clipped to
the arm's fully stretched pose (the two-link cosine is clipped to [-1, 1]); the demonstrator's
targets stay well inside (see tests/test_sim.py).
"""

from __future__ import annotations

import jax.numpy as jnp

from cfgdp_jax.sim import robot


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def arm_ik(grip_pos, hand_yaw):
    """Joint angles [..., 6] (spec.JOINT_NAMES[:6]) putting the `grip` site at `grip_pos`.

    grip_pos: [..., 3] world position (m); hand_yaw: [...] world yaw (rad) of the hand's local z
    axis (horizontal when pointing down). Pure jnp; broadcasts over leading axes.
    """
    grip_pos = jnp.asarray(grip_pos, jnp.float32)
    d = grip_pos - jnp.asarray(robot.SHOULDER, jnp.float32)
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    yaw = jnp.arctan2(dy, dx)
    r = jnp.sqrt(dx * dx + dy * dy)
    down = -(dz + robot.L_HAND)  # wrist point below the shoulder (m, positive downwards)
    l1, l2 = robot.L_UPPER, robot.L_FORE
    c2 = (r * r + down * down - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    elbow = -jnp.arccos(jnp.clip(c2, -1.0, 1.0))  # elbow-down branch
    pitch = jnp.arctan2(down, r) - jnp.arctan2(l2 * jnp.sin(elbow), l1 + l2 * jnp.cos(elbow))
    wrist_pitch = jnp.pi / 2 - pitch - elbow
    wrist_roll = wrap_angle(yaw - hand_yaw)
    return jnp.stack([yaw, pitch, jnp.zeros_like(yaw), elbow, wrist_pitch, wrist_roll], -1)


def reach_margin(grip_pos):
    """1 - (shoulder-to-wrist distance) / (L_UPPER + L_FORE): > 0 means reachable (numpy ok)."""
    grip_pos = jnp.asarray(grip_pos, jnp.float32)
    d = grip_pos - jnp.asarray(robot.SHOULDER, jnp.float32)
    d = d.at[..., 2].add(robot.L_HAND)
    return 1.0 - jnp.linalg.norm(d, axis=-1) / (robot.L_UPPER + robot.L_FORE)
