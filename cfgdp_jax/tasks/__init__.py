"""The tasks (tasks/base.py is the interface): `get(name) -> Task`, `names()`.

Each task lives in its own folder `tasks/<name>/`, whose `__init__.py` defines `TASK`; adding a
task is that folder and one line in REGISTRY. `sim.task` selects one (default DEFAULT).
"""

from __future__ import annotations

import importlib

from cfgdp_jax.config import ConfigError
from cfgdp_jax.tasks.base import MEAN, RATE, Metric, Task, TraceField, column

# task name -> the module that defines TASK (imported on first use)
REGISTRY = {
    "screw": "cfgdp_jax.tasks.screw",
    "press": "cfgdp_jax.tasks.press",
}
DEFAULT = "screw"


def names() -> tuple[str, ...]:
    """The registered task names."""
    return tuple(REGISTRY)


def get(name: str) -> Task:
    """The Task registered as `name` (ConfigError naming sim.task and the choices otherwise)."""
    if name not in REGISTRY:
        raise ConfigError(f"sim.task={name!r}: unknown task (choose from {', '.join(REGISTRY)})")
    task = importlib.import_module(REGISTRY[name]).TASK
    if task.name != name:
        raise ValueError(f"{REGISTRY[name]}.TASK is named {task.name!r}, registered as {name!r}")
    return task


def of(sim_cfg) -> Task:
    """The task of a SimConfig (its `task` setting)."""
    return get(getattr(sim_cfg, "task", DEFAULT))


def of_episode(ep: dict) -> Task:
    """The task of an episode dict (its meta["task"]; episodes from before tasks: DEFAULT)."""
    return get((ep.get("meta") or {}).get("task", DEFAULT))


__all__ = ["REGISTRY", "DEFAULT", "names", "get", "of", "of_episode", "Task", "TraceField", "Metric", "RATE", "MEAN",
           "column"]
