"""The screwing task's closed-loop results and metrics (docs/evaluation.md).

All per-rollout results are pure functions of a rollout's task trace, so they are tested on
hand-built traces and applied unchanged to simulator rollouts:

- success: the episode ended by resting in the end-zone (not by timeout), released, with
  exactly K counted cycles; also "at least K" (success_at_least: K or more cycles, then
  released and retracted), which does not count an extra cycle as a failure;
- repetitive actions: max(0, cycles - K), the redundant screwing cycles (paper, Table I);
  also as extra bolt rotation: max(0, bolt_angle / 60 deg - K), so that strokes that stop
  short of the 45 deg count threshold still show (a demonstrator stroke of the default
  task turns the bolt 60.0 deg, so a perfect demo scores ~0; `legacy` strokes turn it ~61.8
  deg: ~0.06);
- premature stop: the episode ended by resting in the end-zone (the policy retracted and
  stopped) with fewer than K cycles; a rollout that only wanders through the end-zone and
  times out is a timeout, not a premature stop;
- termination step: the control step at which the episode ended (done), or max_steps on
  timeout (the paper's Fig. 4 distribution);
- completion time: termination step / control rate, in seconds, over ALL rollouts (as the
  paper: a timeout counts at the limit, max_steps / control rate, and the timeouts are also
  listed apart); the mean over successful rollouts only is kept beside it.

METRICS declares them for the tables (tasks/base.Metric); `memoryless_ceiling` is the best
success of a policy that cannot tell the K + 1 look-alike decision states apart.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cfgdp_jax.tasks.base import MEAN, RATE, Metric, column
from cfgdp_jax.tasks.screw.spec import PHASE_INDEX

# The tightening stroke of one screwing cycle (the task contract: the handle swings +60 deg);
# extra bolt rotation is counted in these units.
CYCLE_ROTATION_RAD = float(np.radians(60.0))


class RolloutMetrics(NamedTuple):
    cycles: np.ndarray  # int [N] cycles counted at the end
    success: np.ndarray  # bool [N]
    repetitive: np.ndarray  # int [N] max(0, cycles - K)
    premature_stop: np.ndarray  # bool [N]
    timeout: np.ndarray  # bool [N]
    termination_step: np.ndarray  # int [N]
    completion_time_s: np.ndarray  # float [N]
    grasped_ever: np.ndarray  # bool [N] the handle was grasped at some step before the end
    extra_rotation: np.ndarray  # float [N] max(0, bolt_angle / 60 deg - K) at the end (NaN: no trace)
    success_at_least: np.ndarray  # bool [N] ended resting, released in the end-zone, >= K cycles


def rollout_metrics(
    cycles: np.ndarray,
    done: np.ndarray,
    grasped: np.ndarray,
    in_end_zone: np.ndarray,
    phase: np.ndarray,
    *,
    required_cycles: int,
    max_steps: int,
    control_hz: float = 10.0,
    bolt_angle: np.ndarray | None = None,
) -> RolloutMetrics:
    """Metrics of N rollouts from their task traces, each an array [N, T] (or [T] for one).

    `done[n, t]` is True from the step the episode ended (by resting in the end-zone); a rollout
    whose `done` never turns True timed out. Traces may be longer than the episode: values after
    the end are ignored. `bolt_angle` [N, T] (rad, accumulated tightening) gives the extra
    rotation; without it that field is NaN.
    """
    cycles, done, grasped, in_end_zone, phase = (
        np.atleast_2d(np.asarray(a)) for a in (cycles, done, grasped, in_end_zone, phase)
    )
    n, t = cycles.shape
    ended = done.any(axis=1)
    end = np.where(ended, done.argmax(axis=1), t - 1)
    rows = np.arange(n)
    final_cycles = cycles[rows, end].astype(np.int64)
    released_in_zone = (~grasped[rows, end]) & in_end_zone[rows, end]
    rested = ended & (phase[rows, end] == PHASE_INDEX["done"])
    success = rested & released_in_zone & (final_cycles == required_cycles)
    # Premature stop: ended by resting in the end-zone (released) with fewer than K cycles.
    premature = rested & released_in_zone & (final_cycles < required_cycles)
    termination = np.where(ended, end, max_steps).astype(np.int64)
    grasped_ever = (grasped & (np.arange(t)[None, :] <= end[:, None])).any(axis=1)
    if bolt_angle is None:
        extra = np.full(n, np.nan)
    else:
        bolt_end = np.atleast_2d(np.asarray(bolt_angle, np.float64))[rows, end]
        extra = np.maximum(0.0, bolt_end / CYCLE_ROTATION_RAD - required_cycles)
    return RolloutMetrics(
        cycles=final_cycles,
        success=success,
        repetitive=np.maximum(0, final_cycles - required_cycles),
        premature_stop=premature,
        timeout=~ended,
        termination_step=termination,
        completion_time_s=termination / float(control_hz),
        grasped_ever=grasped_ever,
        extra_rotation=extra,
        success_at_least=rested & released_in_zone & (final_cycles >= required_cycles),
    )


def memoryless_ceiling(k: int) -> float:
    """The best success of a policy without memory or S_t that must choose "again or stop" at
    K + 1 states it cannot tell apart (the settled grasp before cycle 1 and after each
    cycle's return): stopping with probability p at each, it succeeds with p (1 - p)^K,
    largest at p = 1 / (K + 1): K^K / (K + 1)^(K + 1) (25 % for K = 1, 14.8 % for K = 2)."""
    k = int(k)
    if k < 0:
        raise ValueError(f"memoryless_ceiling: K={k} must be >= 0")
    return float(k ** k / (k + 1) ** (k + 1))


def outcomes(traces: dict, sim_cfg, max_steps: int | None = None) -> RolloutMetrics:
    """The per-rollout results of closed-loop traces [N, T]: an episode ends when it rested in
    the end-zone (the env's `done` also turns True on timeout, which the metrics count as no
    end)."""
    tr = traces
    return rollout_metrics(tr["cycles"], tr["rested"], tr["grasped"], tr["in_end_zone"], tr["phase"],
                           required_cycles=int(sim_cfg.cycles), max_steps=int(max_steps or sim_cfg.max_steps),
                           control_hz=float(sim_cfg.control_hz), bolt_angle=tr["bolt_angle"])


# Table I's metrics, in its column order (termination_step: table.md only)
METRICS = (
    Metric("success_rate", "success rate (exactly K cycles)", RATE, column("success"),
           short="success (exactly K)"),
    Metric("success_at_least_rate", "success rate (at least K cycles, then retracted)", RATE,
           column("success_at_least"), short="success (at least K, then retracted)"),
    Metric("repetitive_actions", "repetitive actions (cycles beyond K)", MEAN, column("repetitive"),
           short="repetitive actions"),
    Metric("repetitive_rotation", "repetitive actions (extra bolt rotation / 60 deg)", MEAN,
           column("extra_rotation"), short="extra rotation / 60 deg"),
    Metric("completion_time_s", "completion time, all rollouts, timeouts at the limit (s)", MEAN,
           column("completion_time_s"), short="completion time, all rollouts (s)"),
    Metric("completion_time_success_s", "completion time, successful rollouts (s)", MEAN,
           column("completion_time_s", where="success"), short="completion time, successes (s)"),
    Metric("premature_stop_rate", "premature stops", RATE, column("premature_stop")),
    Metric("timeout_rate", "timeouts", RATE, column("timeout")),
    Metric("grasp_rate", "handle grasped (at any step)", RATE, column("grasped_ever"), short="grasped"),
    Metric("cycles", "cycles counted", MEAN, column("cycles")),
    Metric("termination_step", "termination step", MEAN, column("termination_step"), table=False),
)


def task_ceiling(sim_cfg) -> float | None:
    """memoryless_ceiling(K) for the task with the return stroke (where the K + 1 decision
    states look alike); None without it (sim.final_return=false)."""
    return memoryless_ceiling(sim_cfg.cycles) if sim_cfg.final_return else None
