"""The press task's names (light: no jax, so the data layer can read them cheaply)."""

# Task phase, as recorded in the `/task` topic (`phase` field) and in EnvState.task.phase.
PHASES = (
    "reach",  # 0: the button not touched yet
    "press",  # 1: touched before, the presser near the button
    "retract",  # 2: touched before, away from the button, on the way to the end-zone
    "rest",  # 3: touched before, hand in the end-zone
    "done",  # 4: rested for rest_steps (or timed out); episode over
)
PHASE_INDEX = {p: i for i, p in enumerate(PHASES)}
