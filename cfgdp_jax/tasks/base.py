"""The Task interface: everything the simulator, the data files, evaluation, the report and the
films need to know about one task, declared in one place (the task's folder, `tasks/<name>/`).

A task is a frozen `Task` of declarations and pure functions (gymnax-like); `tasks.get(name)`
returns it, `sim.task=<name>` selects it (recorded in the run's config.json and the dataset's
dataset.json, so evaluation uses the data's task). The simulated robot (7 joints, head and wrist
cameras, the arm's MJCF: sim/robot.py, sim/spec.py, sim/ik.py, sim/render.py) is shared; a task
builds its scene on it.

What a task provides (the screwing task, tasks/screw/, is one complete example; nothing below
needs it):

- `make_env(sim_cfg) -> sim.env.Env`: the MJX environment as pure functions (reset, reset_to,
  step, observe, render_inputs, sample_pose; sim/env.py describes the contract). `observe(state)`
  returns a dict holding at least `qpos` f32[7], `qvel` f32[7], `timestep` i32, `done` bool (the
  episode is over: the task ended or timed out; `step` then leaves the state frozen) and
  `success` bool, plus one entry per `trace_fields` name and per `scene_fields` name, plus
  whatever `outcomes` reads (an optional bool `rested`: the episode ended by the task's own
  rule, not by the timeout, is kept as a rollout file's meta.rested). The closed loop keeps
  every key of `observe` per frame. `render_inputs(state)` gives `qpos`, `mocap_pos`,
  `mocap_quat` (what sim/render.py sets on the model). The state is a pytree with `timestep`
  (i32, S_t), `pose` and `params`; `env.default_params` (a NamedTuple of scalars, traced) are the
  per-episode settings, from the shared `config.SimConfig` (cycles = K, max_steps, rest_steps,
  control_hz, substeps, the demonstrator's speed_spread / max_pause_steps, ...);
  `reset(key, params)` draws the initial condition (`sample_pose(key)`: a f32 vector the task
  defines, recorded in every episode's meta by `pose_meta`).
- `make_demo(sim_cfg) -> sim.env.Demo` and `max_demo_steps(sim_cfg) -> int`: the scripted
  demonstrator, `Demo(plan(pose, key) -> plan pytree, action(plan, S_t) -> f32[7] joint
  targets)`, pure and vmappable; `max_demo_steps` bounds a demo's length.
- `build_mjcf(sim_cfg) -> str`: the scene's MJCF (what `make_env` compiles; the presentation
  renderer adds its camera to it). Use sim/robot.py's pieces for the robot.
- `trace_fields`: the per-step episode fields beyond qpos / qvel / action / timestep / images,
  as `TraceField(name, dtype, schema)` (schema: the JSON-Schema property of the field in the
  MCAP `/task` topic). Episodes (data/episode.py), MCAP files (`/task` topic, schema
  `state_schema_name`), datasets and the demos' cutting use exactly these.
- `scene_fields`: per-step float32 TraceFields beyond the trace that the films need to rebuild
  the scene exactly (ep["scene"], the optional `/scene` topic of rollout files, schema
  cfgdp.SceneState; may be empty).
- `outcomes(traces, sim_cfg, max_steps) -> {name: np.ndarray [N]}` (a dict, or a NamedTuple
  of arrays, which reads by attribute): per-rollout results of
  N rollouts from their closed-loop traces ({observe key: [N, T]}; values after the end repeat
  the frozen state). Pure numpy. Every `Metric.values` reads this dict; evaluation writes it
  into metrics.json's per_rollout. It must hold "success" (bool), "timeout" (bool) and
  "termination_step" (int) (the report's paired differences, histograms and film picks use
  them).
- `metrics`: the declared metrics, in table order: `Metric(key, label, kind, values, unit,
  table, short)`; kind RATE (a 0/1 value per rollout, Wilson interval, shown in %) or MEAN
  (bootstrap interval of the mean); `values(outcomes) -> float64 [n]` (n may be below N, e.g.
  over successful rollouts only; `column(name, where=None)` builds the usual one); `table`:
  a column of Table I (`short`: its header), else table.md only. One must be "success_rate"
  (the evaluation's log and table.md's rollout count, and the report, read it).
  evaluation/metrics.summarize, table.md, Table I and the lambda / clock studies loop over them.
- `dataset_stats(episodes, sim_cfg) -> dict`: JSON-ready statistics of the demos, merged into
  dataset.json's summary (each episode a dict of its trace fields and meta; tasks/stats.py has
  helpers).
- `film_overlay(ep, t, lam) -> list[str]` and `film_outcome(ep) -> str`: the films' text lines
  of frame t below the policy's name (`lam`: the guidance factor, formatted; show S_t and it)
  and the outcome banner of the last frame (one of `outcome_colors`' keys, RGB);
  `scene_states(ep, sim_cfg) -> (qpos [T, nq], mocap_pos, mocap_quat)`: the recorded episode's
  scene for the presentation renderer.
- `episode_meta(sim_cfg) -> dict` and `pose_meta(pose) -> dict`: the task's keys of every
  episode's meta (e.g. required_cycles, the initial condition); `meta_fields` names them (the
  episode files must have them).
- `memoryless_ceiling(sim_cfg) -> float | None`: the best success rate of a policy without
  memory or S_t (None where no such bound is derived).
- `decision_steps(trace, K) -> (first, cycle_ends)` (optional): where one episode's decisions
  fall in S_t, from its trace fields ({name: [T]}): `first` the step of the first decision
  (-1 if never reached; named `decision_name`, e.g. "grasp"), `cycle_ends` int [K] the step
  each cycle k = 1..K is counted (-1 if never). The lambda study (evaluation/lambda_study.py)
  takes its S_t0 candidates and the schedules' lambda at the decisions from them, and reports
  `decision_metric` (the RATE metric of reaching the first decision) beside the success;
  `cfgdp paper` needs them.

- `state_schema_name`, `state_schema_description`, `scene_schema_description`: the MCAP
  schema name (e.g. "cfgdp.PressTaskState") and descriptions of the `/task` and `/scene`
  messages; `file_metadata`: extra keys of the files' `cfgdp` metadata record (e.g. the names of
  an enumerated field's values).

Adding a task: a folder `tasks/<name>/` whose `__init__.py` defines `TASK = Task(...)`, and its
name in `tasks/__init__.REGISTRY`. Nothing else changes. Keep that `__init__.py` light to
import (numpy; import the jax / MJX modules inside make_env / make_demo): the data layer reads
the registry to validate episodes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np


@dataclass(frozen=True)
class TraceField:
    """One per-step episode field of a task: its name, numpy dtype (bool, int32 or float32)
    and its JSON-Schema property in the MCAP `/task` topic ({"type": ..., "description": ...})."""

    name: str
    dtype: Any
    schema: Mapping[str, Any] = field(default_factory=dict)

    def json_value(self, a: np.ndarray) -> list:
        """The column as JSON values (float32 -> the exact float64, which round-trips)."""
        a = np.asarray(a)
        if np.dtype(self.dtype).kind == "f":
            return a.astype(np.float64).tolist()
        return a.astype(self.dtype).tolist()


RATE, MEAN = "rate", "mean"


@dataclass(frozen=True)
class Metric:
    """One declared metric: summary `key` (metrics.json, table.md), `label` (the tables' row /
    column name), `kind` RATE (Wilson interval, shown in %) or MEAN (bootstrap interval of the
    mean), `values(outcomes) -> float64 [n]` the per-rollout values it averages, `unit`
    (printed after a mean), `table` (a column of Table I)."""

    key: str
    label: str
    kind: str
    values: Callable[[Mapping[str, np.ndarray]], np.ndarray]
    unit: str = ""
    table: bool = True
    short: str = ""  # a short column name for wide tables (default: label)

    @property
    def is_rate(self) -> bool:
        return self.kind == RATE

    @property
    def column(self) -> str:
        return self.short or self.label


def column(name: str, where: str | None = None) -> Callable[[Mapping[str, np.ndarray]], np.ndarray]:
    """Metric.values reading outcomes[name] as float64 (optionally only where outcomes[where])."""
    def values(out):
        x = np.asarray(out[name], np.float64)
        if where is not None:
            x = x[np.asarray(out[where], bool)]
        return x[~np.isnan(x)]

    values.__name__ = f"column_{name}" + (f"_where_{where}" if where else "")
    return values


@dataclass(frozen=True)
class Task:
    """A task (see the module docstring for what each field must do)."""

    name: str
    description: str
    make_env: Callable[[Any], Any]
    make_demo: Callable[[Any], Any]
    max_demo_steps: Callable[[Any], int]
    build_mjcf: Callable[[Any], str]
    trace_fields: tuple[TraceField, ...]
    outcomes: Callable[..., dict]
    metrics: tuple[Metric, ...]
    dataset_stats: Callable[..., dict]
    film_overlay: Callable[[dict, int, str], list]
    film_outcome: Callable[[dict], str]
    scene_states: Callable[[dict, Any], tuple]
    outcome_colors: Mapping[str, tuple] = field(default_factory=dict)
    scene_fields: tuple[TraceField, ...] = ()
    episode_meta: Callable[[Any], dict] = lambda sim_cfg: {}
    pose_meta: Callable[[Any], dict] = lambda pose: {"pose": [float(v) for v in pose]}
    memoryless_ceiling: Callable[[Any], float | None] = lambda sim_cfg: None
    # the lambda study's decisions (None: the task has none declared; lambda_study refuses it)
    decision_steps: Callable[[Mapping[str, np.ndarray], int], tuple] | None = None
    decision_name: str = "first decision"  # what decision_steps' `first` is (e.g. "grasp")
    decision_metric: str = "success_rate"  # the metric key of reaching the first decision
    state_schema_name: str = "cfgdp.TaskState"
    state_schema_description: str = "Task state at this control step."
    scene_schema_description: str = "Scene state beyond the joints and the task state (/task)."
    meta_fields: tuple[str, ...] = ()  # meta keys every episode of the task has (episode_meta, pose_meta)
    file_metadata: Mapping[str, Any] = field(default_factory=dict)  # extra keys of the MCAP `cfgdp` record

    # -- derived -------------------------------------------------------------------------------
    @property
    def field_dtypes(self) -> dict[str, Any]:
        """{trace field name: numpy dtype}, in declaration order."""
        return {f.name: f.dtype for f in self.trace_fields}

    @property
    def field_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.trace_fields)

    @property
    def scene_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.scene_fields)

    def metric(self, key: str) -> Metric:
        for m in self.metrics:
            if m.key == key:
                return m
        raise KeyError(f"task {self.name!r} declares no metric {key!r} "
                       f"(declared: {', '.join(m.key for m in self.metrics)})")
