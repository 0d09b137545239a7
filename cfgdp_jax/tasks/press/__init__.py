"""The button-pressing task (docs/tasks.md): press a button that looks the same before and after
every press K = sim.cycles times, then retract to the end-zone and rest."""

from __future__ import annotations


def memoryless_ceiling(sim_cfg) -> float:
    """The best success of a policy without memory or S_t: it must choose "press again or
    retract" at K + 1 look-alike states (the settled hover after 0..K presses); retracting with
    probability p at each, it succeeds with p (1 - p)^K, largest at p = 1 / (K + 1):
    K^K / (K + 1)^(K + 1) (10.5 % for K = 3)."""
    k = int(sim_cfg.cycles)
    return float(k ** k / (k + 1) ** (k + 1))
