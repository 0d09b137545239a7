"""The button-pressing task: press a push button K = sim.cycles times (a press counts once the
cap's travel passes 70 %; the button looks the same before and after every press: no counter,
no light), then retract to the end-zone and rest (docs/press.md).

    scene.py         the MJCF (plate, kinematic button cap, end-zone on the shared robot)
    env.py           the step rules and termination (make_env)
    demonstrator.py  the scripted expert (make_demo)
    metrics.py       per-rollout results, the declared metrics, the memoryless ceiling
    stats.py         the demos' press-count statistics (dataset.json)
    film.py          the films' overlay, outcome and recorded scene
    spec.py          the phase names

The decision "press again or retract" is taken at K + 1 look-alike states (the settled hover
above the button after 0..K presses), so a policy without memory or S_t succeeds at most
K^K / (K + 1)^(K + 1) of the time (10.5 % for K = 3). The trace keeps the screwing task's
field names where the meaning carries over (`cycles`: presses counted, `required_cycles`: K),
so the data layer's dataset checks and the lambda / clock studies read them unchanged.

This module imports only the light parts (numpy); env, demonstrator and film's scene loading
(jax, MJX) load on first use.
"""

from __future__ import annotations

import numpy as np

from cfgdp_jax.tasks.base import Task, TraceField
from cfgdp_jax.tasks.press import metrics, spec, stats
from cfgdp_jax.tasks.press.metrics import memoryless_ceiling

TRACE_FIELDS = (
    TraceField("cycles", np.int32, {"type": "integer", "minimum": 0,
                                    "description": "button presses counted so far (the cap's travel past 70 %)"}),
    TraceField("travel", np.float32, {"type": "number", "minimum": 0,
                                      "description": "the button cap's travel in m (0 = up, 0.01 = fully pressed)"}),
    TraceField("pressing", np.bool_, {"type": "boolean", "description": "the finger tips are on the cap (travel > 0)"}),
    TraceField("in_end_zone", np.bool_, {"type": "boolean", "description": "the hand is inside the end-zone box"}),
    TraceField("phase", np.int32, {"type": "integer", "minimum": 0, "maximum": 4,
                                   "description": "0 reach, 1 press, 2 retract, 3 rest, 4 done (cfgdp_jax.tasks.press.spec.PHASES)"}),
)

# the films' outcome banners (film.outcome_of)
OUTCOME_RGB = {"success": (40, 170, 60), "premature stop": (200, 120, 20), "repeated presses": (200, 40, 40),
               "timeout": (120, 120, 120), "failure": (120, 40, 160)}


def _pose_meta(pose) -> dict:
    x, y, yaw = (float(v) for v in pose)
    return {"plate_pose": {"x": x, "y": y, "yaw": yaw}}


def _make_env(sim_cfg):
    from cfgdp_jax.tasks.press import env

    return env.make_env(sim_cfg)


def _make_demo(sim_cfg):
    from cfgdp_jax.tasks.press import demonstrator

    return demonstrator.make_demo(sim_cfg)


def _max_demo_steps(sim_cfg) -> int:
    from cfgdp_jax.tasks.press import demonstrator

    return demonstrator.max_demo_steps(sim_cfg)


def _build_mjcf(sim_cfg) -> str:
    from cfgdp_jax.tasks.press import scene

    return scene.build_mjcf(sim_cfg)


def _film(name):
    def call(*args):
        from cfgdp_jax.tasks.press import film

        return getattr(film, name)(*args)

    call.__name__ = name
    return call


TASK = Task(
    name="press",
    description="press a look-alike push button K times, then retract and rest in the end-zone",
    make_env=_make_env,
    make_demo=_make_demo,
    max_demo_steps=_max_demo_steps,
    build_mjcf=_build_mjcf,
    trace_fields=TRACE_FIELDS,
    outcomes=metrics.outcomes,
    metrics=metrics.METRICS,
    dataset_stats=stats.dataset_stats,
    film_overlay=_film("overlay"),
    film_outcome=_film("outcome_of"),
    scene_states=_film("scene_states"),
    outcome_colors=OUTCOME_RGB,
    episode_meta=lambda sim_cfg: {"required_cycles": int(sim_cfg.cycles)},
    pose_meta=_pose_meta,
    meta_fields=("plate_pose", "required_cycles"),
    memoryless_ceiling=memoryless_ceiling,
    decision_steps=stats.decision_steps,
    decision_name="first touch",
    decision_metric="press_rate",
    state_schema_name="cfgdp.PressTaskState",
    state_schema_description="Button-pressing task state at this control step.",
    file_metadata={"phases": list(spec.PHASES)},
)

__all__ = ["TASK", "TRACE_FIELDS", "memoryless_ceiling"]
