"""The press task's closed-loop results and metrics (tasks/base.py: `outcomes`, METRICS).

Pure numpy functions of a rollout's task trace (tested on hand-built traces):

- success: ended by resting in the end-zone (not by timeout), off the button, with exactly K
  counted presses; success_at_least: K or more;
- repetitive actions: max(0, presses - K), the presses beyond K;
- premature stop: ended by resting in the end-zone with fewer than K presses;
- partial presses: strokes on the cap that did not count (touches of the cap minus counted
  presses, at least 0): presses stopped short of the count threshold;
- termination step / completion time as the screwing task's (a timeout counts at the limit).
"""

from __future__ import annotations

import numpy as np

from cfgdp_jax.tasks.base import MEAN, RATE, Metric, column
from cfgdp_jax.tasks.press.spec import PHASE_INDEX


def memoryless_ceiling(sim_cfg) -> float:
    """The best success of a policy without memory or S_t: it must choose "press again or
    retract" at K + 1 look-alike states (the settled hover after 0..K presses); retracting with
    probability p at each, it succeeds with p (1 - p)^K, largest at p = 1 / (K + 1):
    K^K / (K + 1)^(K + 1) (10.5 % for K = 3)."""
    k = int(sim_cfg.cycles)
    return float(k ** k / (k + 1) ** (k + 1))


def rollout_outcomes(cycles, rested, pressing, in_end_zone, phase, *, required_cycles: int, max_steps: int,
                     control_hz: float = 10.0) -> dict:
    """Per-rollout results of N rollouts from their traces, each [N, T] (or [T] for one).
    `rested[n, t]` is True from the step the episode ended by resting; a rollout whose `rested`
    never turns True timed out. Values after the end are ignored."""
    cycles, rested, pressing, in_end_zone, phase = (
        np.atleast_2d(np.asarray(a)) for a in (cycles, rested, pressing, in_end_zone, phase))
    n, t = cycles.shape
    ended = rested.any(axis=1)
    end = np.where(ended, rested.argmax(axis=1), t - 1)
    rows = np.arange(n)
    final = cycles[rows, end].astype(np.int64)
    off_in_zone = ~pressing[rows, end].astype(bool) & in_end_zone[rows, end].astype(bool)
    by_rest = ended & (phase[rows, end] == PHASE_INDEX["done"]) & off_in_zone
    live = np.arange(t)[None, :] <= end[:, None]
    p = pressing.astype(bool) & live
    touches = p[:, 0].astype(np.int64) + (p[:, 1:] & ~p[:, :-1]).sum(axis=1)  # strokes onto the cap
    termination = np.where(ended, end, max_steps).astype(np.int64)
    return {
        "cycles": final,
        "success": by_rest & (final == required_cycles),
        "success_at_least": by_rest & (final >= required_cycles),
        "repetitive": np.maximum(0, final - required_cycles),
        "premature_stop": by_rest & (final < required_cycles),
        "timeout": ~ended,
        "termination_step": termination,
        "completion_time_s": termination / float(control_hz),
        "pressed_ever": p.any(axis=1),
        "touches": touches.astype(np.int64),
        "partial_presses": np.maximum(0, touches - final).astype(np.int64),
    }


def outcomes(traces: dict, sim_cfg, max_steps: int | None = None) -> dict:
    """`rollout_outcomes` of closed-loop traces {observe key: [N, T]}."""
    tr = traces
    return rollout_outcomes(tr["cycles"], tr["rested"], tr["pressing"], tr["in_end_zone"], tr["phase"],
                            required_cycles=int(sim_cfg.cycles), max_steps=int(max_steps or sim_cfg.max_steps),
                            control_hz=float(sim_cfg.control_hz))


METRICS = (
    Metric("success_rate", "success rate (exactly K presses)", RATE, column("success"),
           short="success (exactly K)"),
    Metric("success_at_least_rate", "success rate (at least K presses, then retracted)", RATE,
           column("success_at_least"), short="success (at least K, then retracted)"),
    Metric("repetitive_actions", "repetitive actions (presses beyond K)", MEAN, column("repetitive"),
           short="repetitive actions"),
    Metric("partial_presses", "partial presses (touches of the cap that did not count)", MEAN,
           column("partial_presses"), short="partial presses"),
    Metric("completion_time_s", "completion time, all rollouts, timeouts at the limit (s)", MEAN,
           column("completion_time_s"), short="completion time, all rollouts (s)"),
    Metric("completion_time_success_s", "completion time, successful rollouts (s)", MEAN,
           column("completion_time_s", where="success"), short="completion time, successes (s)"),
    Metric("premature_stop_rate", "premature stops", RATE, column("premature_stop")),
    Metric("timeout_rate", "timeouts", RATE, column("timeout")),
    Metric("press_rate", "button touched (at any step)", RATE, column("pressed_ever"), short="touched"),
    Metric("cycles", "presses counted", MEAN, column("cycles")),
    Metric("termination_step", "termination step", MEAN, column("termination_step"), table=False),
)
