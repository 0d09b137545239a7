"""The screwing task: grasp a ratchet wrench's handle, tighten the bolt in K stroke cycles
(a stroke counts once it passes 45 deg), release, and rest in the end-zone (docs/sim.md).

    scene.py         the MJCF (workpiece, wrench, bolt, end-zone on the shared robot)
    env.py           the step rules and termination (make_env)
    demonstrator.py  the scripted expert (make_demo)
    metrics.py       per-rollout results, the declared metrics, the memoryless ceiling
    stats.py         the demos' cycle-end statistics (dataset.json)
    film.py          the films' overlay, outcome and recorded scene
    spec.py          the phase names

This module imports only the light parts (numpy); env, demonstrator and film (jax, MJX) load
on first use.
"""

from __future__ import annotations

import numpy as np

from cfgdp_jax.tasks.base import Task, TraceField
from cfgdp_jax.tasks.screw import metrics, scene, spec, stats

TRACE_FIELDS = (
    TraceField("cycles", np.int32, {"type": "integer", "minimum": 0,
                                    "description": "screwing cycles counted so far (a tighten stroke past 45 deg)"}),
    TraceField("bolt_angle", np.float32, {"type": "number", "description": "bolt rotation in rad, tightening positive"}),
    TraceField("grasped", np.bool_, {"type": "boolean", "description": "the hand holds the wrench handle"}),
    TraceField("in_end_zone", np.bool_, {"type": "boolean", "description": "the hand is inside the end-zone box"}),
    TraceField("phase", np.int32, {"type": "integer", "minimum": 0, "maximum": 4,
                                   "description": "0 reach, 1 screw, 2 retract, 3 rest, 4 done (cfgdp_jax.tasks.screw.env.PHASES)"}),
)


# the films' outcome banners (tasks/screw/film.outcome_of)
OUTCOME_RGB = {"success": (40, 170, 60), "premature stop": (200, 120, 20), "repeated cycles": (200, 40, 40),
               "timeout": (120, 120, 120), "failure": (120, 40, 160)}


def _pose_meta(pose) -> dict:
    x, y, yaw = (float(v) for v in pose)
    return {"workpiece_pose": {"x": x, "y": y, "yaw": yaw}}


def _make_env(sim_cfg):
    from cfgdp_jax.tasks.screw import env

    return env.make_env(sim_cfg)


def _make_demo(sim_cfg):
    from cfgdp_jax.tasks.screw import demonstrator

    return demonstrator.make_demo(sim_cfg)


def _max_demo_steps(sim_cfg) -> int:
    from cfgdp_jax.tasks.screw import demonstrator

    return demonstrator.max_demo_steps(sim_cfg)


def _film(name):
    def call(*args):
        from cfgdp_jax.tasks.screw import film

        return getattr(film, name)(*args)

    call.__name__ = name
    return call


TASK = Task(
    name="screw",
    description="screw a bolt with a ratchet wrench in K stroke cycles, then release and rest in the end-zone",
    make_env=_make_env,
    make_demo=_make_demo,
    max_demo_steps=_max_demo_steps,
    build_mjcf=scene.build_mjcf,
    trace_fields=TRACE_FIELDS,
    scene_fields=(TraceField("wrench_angle", np.float32, {
        "type": "number", "description": "wrench angle in rad (0 at reset, tightening positive)"}),),
    outcomes=metrics.outcomes,
    metrics=metrics.METRICS,
    dataset_stats=stats.dataset_stats,
    film_overlay=_film("overlay"),
    film_outcome=_film("outcome_of"),
    scene_states=_film("scene_states"),
    outcome_colors=OUTCOME_RGB,
    episode_meta=lambda sim_cfg: {"required_cycles": int(sim_cfg.cycles)},
    pose_meta=_pose_meta,
    memoryless_ceiling=metrics.task_ceiling,
    decision_steps=stats.decision_steps,
    decision_name="grasp",
    decision_metric="grasp_rate",
    state_schema_name="cfgdp.TaskState",
    state_schema_description="Ratchet-screwing task state at this control step.",
    scene_schema_description="Scene state beyond the joints, the workpiece pose (metadata) and the bolt angle "
                             "(/task): with them the scene is rebuilt exactly (rollouts written by evaluation).",
    meta_fields=("workpiece_pose", "required_cycles"),
    file_metadata={"phases": list(spec.PHASES)},
)
