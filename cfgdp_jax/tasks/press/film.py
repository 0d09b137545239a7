"""The press task in the films (evaluation/film.py): the overlay text, the outcome banner and
the recorded scene (plate pose, cap travel) of an episode."""

from __future__ import annotations

import numpy as np

from cfgdp_jax.tasks.press.metrics import rollout_outcomes
from cfgdp_jax.tasks.press.spec import PHASE_INDEX, PHASES


def outcome_of(ep: dict) -> str:
    """The rollout's outcome: success, repeated presses (more than K counted), premature stop
    (rested with fewer than K), timeout, failure."""
    phase = np.asarray(ep["phase"])
    rested = ep["meta"].get("rested")  # rollout files: ended by resting (not by the timeout)
    if rested is None:  # other files: resting at the end, off the button in the end-zone
        rested = phase[-1] == PHASE_INDEX["done"] and ep["in_end_zone"][-1] and not ep["pressing"][-1]
    done = np.zeros(len(phase), bool)
    done[-1] = bool(rested)
    m = rollout_outcomes(ep["cycles"], done, ep["pressing"], ep["in_end_zone"], phase,
                         required_cycles=int(ep["meta"]["required_cycles"]), max_steps=len(phase))
    if m["success"][0]:
        return "success"
    if m["repetitive"][0] > 0:
        return "repeated presses"
    if m["premature_stop"][0]:
        return "premature stop"
    if m["timeout"][0]:
        return "timeout"
    return "failure"


def overlay(ep: dict, t: int, lam: str) -> list[str]:
    """The overlay lines of frame t below the policy's name (`lam`: lambda, formatted)."""
    return [f"S_t {int(ep['timestep'][t])}   presses {int(ep['cycles'][t])}/{int(ep['meta']['required_cycles'])}",
            f"lambda {lam}   phase {PHASES[int(ep['phase'][t])]}"]


def scene_states(ep: dict, sim_cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(qpos [T, 7], mocap_pos [T, 2, 3], mocap_quat [T, 2, 4]) of a recorded episode: the exact
    scene of every frame (the plate pose from the metadata, the cap from the `travel` trace)."""
    from cfgdp_jax.tasks.press import scene

    p = ep["meta"]["plate_pose"]
    travel = np.asarray(ep["travel"], np.float64)
    T = len(travel)
    mpos = np.zeros((T, scene.NMOCAP, 3))
    mpos[:, :, 0], mpos[:, :, 1] = p["x"], p["y"]
    mpos[:, scene.MOCAP_PLATE, 2] = scene.PLATE_Z
    mpos[:, scene.MOCAP_CAP, 2] = scene.CAP_TOP_REST - travel
    mquat = np.zeros((T, scene.NMOCAP, 4))
    mquat[..., 0], mquat[..., 3] = np.cos(0.5 * p["yaw"]), np.sin(0.5 * p["yaw"])
    return np.asarray(ep["qpos"], np.float64), mpos, mquat
