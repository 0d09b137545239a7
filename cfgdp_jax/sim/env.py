"""The environment contract every task implements (tasks/base.py; the screwing task's is
tasks/screw/env.py), as gymnax-style pure functions over a pytree state (MJX physics).

    env = tasks.of(sim_cfg).make_env(sim_cfg)    # or sim/scripted.cached_env(sim_cfg)
    state = env.reset(key)                       # or env.reset(key, params), env.reset_to(pose)
    state = env.step(state, action)              # action: float32[7] absolute joint targets
    obs = env.observe(state)                     # dict: qpos[7], qvel[7], timestep, done,
                                                 # success, the task's trace fields, ...
    env.render_inputs(state)                     # qpos / mocap arrays for sim/render.py

All functions are pure and trace under jit / vmap (vmap over the leading axis of `state` and
`action`, and of `key` for reset). One `step` is one control step (1 / sim.control_hz). Once
`observe(state)["done"]` the state is frozen: `step` returns it unchanged, so batched rollouts
of different lengths are easy. The state is a pytree with at least `timestep` (int32, S_t:
control steps since reset), `pose` (the initial condition, f32[...]) and `params` (the
per-episode settings, a pytree of scalars: `default_params` unless reset is given others).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco


class Env(NamedTuple):
    sim_cfg: Any
    mj_model: mujoco.MjModel
    mjx_model: Any
    default_params: Any  # the task's per-episode settings (a NamedTuple of scalars, traced)
    reset: Callable[..., Any]  # (key, params=None) -> state
    reset_to: Callable[..., Any]  # (pose, params=None) -> state
    step: Callable[[Any, jax.Array], Any]
    observe: Callable[[Any], dict]
    render_inputs: Callable[[Any], dict]  # qpos, mocap_pos, mocap_quat of the state
    sample_pose: Callable[[jax.Array], jax.Array]  # key -> the initial condition


class Demo(NamedTuple):
    """A scripted demonstrator as a pair of pure functions (what sim/scripted.py runs)."""

    plan: Callable[[jax.Array, jax.Array], Any]  # (pose, key) -> plan (a pytree with `speed` [])
    action: Callable[[Any, jax.Array], jax.Array]  # (plan, S_t) -> f32[7] joint targets


def finish_step(state, new, done_phase: int):
    """The task-independent end of an env step (the state's `task` has hold_left, done and
    phase): while the clock perturbation holds (state.task.hold_left > 0) the arm, the tool and
    the task stand still (the physics is not stepped) and only S_t counts on, to the timeout;
    once done, the state is frozen. `new` is the state the task's rules stepped to."""
    tk, t = state.task, new.timestep
    held_done = t >= state.params.max_steps
    held = state._replace(timestep=t, task=tk._replace(
        hold_left=tk.hold_left - 1, done=held_done,
        phase=jnp.where(held_done, done_phase, tk.phase).astype(jnp.int32)))
    new = jax.tree.map(lambda h, nw: jnp.where(tk.hold_left > 0, h, nw), held, new)
    return jax.tree.map(lambda old, nw: jnp.where(tk.done, old, nw), state, new)


def yaw_quat(yaw):
    """Quaternion (w, x, y, z) [..., 4] of a rotation by `yaw` rad about +z."""
    h = 0.5 * jnp.asarray(yaw, jnp.float32)
    z = jnp.zeros_like(h)
    return jnp.stack([jnp.cos(h), z, z, jnp.sin(h)], -1)
