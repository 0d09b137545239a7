"""The process environment every entry point sets up before jax and mujoco start.

    from cfgdp_jax.runtime import setup_environment
    setup_environment()          # first thing: `cfgdp` (cli.py), tests/conftest.py, experiments/

XLA_FLAGS=--xla_cpu_use_fusion_emitters=false: MJX physics on the CPU is ~30x faster without
XLA's fusion emitters (the training step asks for them back per computation:
training/train.train_compiler_options). MUJOCO_GL=egl: headless rendering (EGL; Mesa's
software rasteriser on a machine without a GPU). A value already in the environment wins.
jax reads XLA_FLAGS when its backend starts and mujoco reads MUJOCO_GL when it is imported, so
this must run before either (docs/ARCHITECTURE.md, "Entry points").
"""

from __future__ import annotations

import os

ENVIRONMENT_DEFAULTS = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=false", "MUJOCO_GL": "egl"}


def setup_environment() -> None:
    """Set ENVIRONMENT_DEFAULTS where the environment has no value of its own."""
    for name, value in ENVIRONMENT_DEFAULTS.items():
        os.environ.setdefault(name, value)
