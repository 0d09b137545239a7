"""The screwing task's names (light: no jax, so the data layer can read them cheaply)."""

# Task phase, as recorded in the `/task` topic (`phase` field) and in EnvState.task.phase.
PHASES = (
    "reach",  # 0: not yet grasped
    "screw",  # 1: handle grasped
    "retract",  # 2: released after grasping, on the way to the end-zone
    "rest",  # 3: hand resting in the end-zone
    "done",  # 4: rested for rest_steps; episode over
)
PHASE_INDEX = {p: i for i, p in enumerate(PHASES)}
