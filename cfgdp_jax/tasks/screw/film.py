"""The screwing task in the films (evaluation/film.py): the overlay text, the outcome banner and
the recorded scene (workpiece pose, bolt and wrench angle) of an episode."""

from __future__ import annotations

import jax
import numpy as np

from cfgdp_jax.tasks.screw import env as screw_env
from cfgdp_jax.tasks.screw import scene
from cfgdp_jax.tasks.screw.spec import PHASE_INDEX, PHASES
from cfgdp_jax.tasks.screw.metrics import rollout_metrics

def outcome_of(ep: dict) -> str:
    """The rollout's outcome (rollout_metrics on its task trace): success, repeated cycles
    (more than K counted), premature stop (rested with fewer than K), timeout, failure."""
    phase = np.asarray(ep["phase"])
    rested = ep["meta"].get("rested")  # rollout files: ended by resting (not by the timeout)
    if rested is None:  # other files: resting at the end, released in the end-zone
        rested = phase[-1] == PHASE_INDEX["done"] and ep["in_end_zone"][-1] and not ep["grasped"][-1]
    done = np.zeros(len(phase), bool)
    done[-1] = bool(rested)
    m = rollout_metrics(ep["cycles"], done, ep["grasped"], ep["in_end_zone"], phase,
                        required_cycles=int(ep["meta"]["required_cycles"]), max_steps=len(phase))
    if m.success[0]:
        return "success"
    if m.repetitive[0] > 0:
        return "repeated cycles"
    if m.premature_stop[0]:
        return "premature stop"
    if m.timeout[0]:
        return "timeout"
    return "failure"


def overlay(ep: dict, t: int, lam: str) -> list[str]:
    """The overlay lines of frame t below the policy's name (`lam`: lambda, formatted)."""
    return [f"S_t {int(ep['timestep'][t])}   cycles {int(ep['cycles'][t])}/{int(ep['meta']['required_cycles'])}",
            f"lambda {lam}   phase {PHASES[int(ep['phase'][t])]}"]


def scene_states(ep: dict, sim_cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(qpos [T, 7], mocap_pos [T, 3, 3], mocap_quat [T, 3, 4]) of a recorded episode: the
    exact scene of every frame (wrench angle from `/scene`, else rebuilt from the joints)."""
    p = ep["meta"]["workpiece_pose"]
    pose = np.asarray([p["x"], p["y"], p["yaw"]], np.float32)
    if ep.get("scene") is not None:
        wrench = np.asarray(ep["scene"]["wrench_angle"], np.float32)
    else:
        wrench = estimate_wrench_angle(scene.load_model(sim_cfg), ep["qpos"], ep["grasped"], pose)
    sink = screw_env.sink_per_rad(sim_cfg)
    mpos, mquat = jax.jit(jax.vmap(lambda w, b: screw_env.mocap_for(pose, w, b, sink=sink)))(
        wrench, np.asarray(ep["bolt_angle"], np.float32))
    return np.asarray(ep["qpos"], np.float64), np.asarray(mpos), np.asarray(mquat)


def estimate_wrench_angle(model, qpos, grasped, pose) -> np.ndarray:
    """Wrench angle float32 [T] rebuilt from the joints for files written without `/scene`
    (an approximation): while grasped the handle follows the grip site's angle about the bolt
    axis (offset fixed at each grasp, so the angle is continuous), else it stays where it was.
    `model`: the task's MjModel (grip site), qpos [T, nq], grasped bool [T], pose (x, y, yaw)."""
    import mujoco

    d = mujoco.MjData(model)
    grip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "grip")
    x, y, yaw = (float(v) for v in pose)
    out = np.zeros(len(qpos), np.float32)
    w, offset, was = 0.0, 0.0, False
    for t in range(len(qpos)):
        d.qpos[:] = np.asarray(qpos[t], np.float64)
        mujoco.mj_kinematics(model, d)
        gx, gy = d.site_xpos[grip][:2]
        a = yaw + scene.HANDLE_PHI0 - np.arctan2(gy - y, gx - x)
        if bool(grasped[t]):
            if not was:
                offset = w - a
            w = a + offset
        was = bool(grasped[t])
        out[t] = w
    return out
