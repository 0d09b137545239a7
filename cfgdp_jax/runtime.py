"""The process environment every entry point sets up before jax and mujoco start.

    from cfgdp_jax.runtime import setup_environment
    setup_environment()          # first thing: `cfgdp` (cli.py), tests/conftest.py, experiments/

XLA_FLAGS=--xla_cpu_use_fusion_emitters=false: MJX physics on the CPU is ~30x faster without
XLA's fusion emitters (the training step asks for them back per computation:
training/train.train_compiler_options). MUJOCO_GL=egl: headless rendering (EGL; Mesa's
software rasteriser on a machine without a GPU).
JAX_COMPILATION_CACHE_DIR: jax's persistent compilation cache, in the user's cache directory
($XDG_CACHE_HOME or ~/.cache, then cfgdp_jax/xla), capped at JAX_COMPILATION_CACHE_MAX_SIZE
bytes (least recently used entries go first). A computation that took >= 1 s to compile is
stored there, keyed by its HLO, the compile options, XLA_FLAGS, jax's version and the device;
a later process that builds the same computation (the next seed's training, a resumed run,
every evaluation of a run) loads it instead: the `cpu` training step's compilation, ~15-30 s on
a 2-core CPU, becomes ~3-8 s. JAX_ENABLE_COMPILATION_CACHE=false turns it off.
A value already in the environment wins. jax reads these when it is imported or its backend
starts and mujoco reads MUJOCO_GL when it is imported, so this must run before either
(docs/ARCHITECTURE.md, "Entry points").
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import sys

ENVIRONMENT_DEFAULTS = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=false", "MUJOCO_GL": "egl",
                        "JAX_COMPILATION_CACHE_MAX_SIZE": str(4 * 2**30)}


def compilation_cache_dir() -> str:
    """The default persistent compilation cache: $XDG_CACHE_HOME (or ~/.cache)/cfgdp_jax/xla."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "cfgdp_jax", "xla")


# XLA's CPU backend at LLVM -O0: the same XLA programs (the HLO optimisations all run) compiled
# ~30 % faster into slower kernels, results equal to float32 rounding. For the test suite, which
# compiles hundreds of small programs and runs each a few times (pytest 812 -> 570 s on a 2-core CPU).
FAST_COMPILE_XLA_FLAGS = "--xla_backend_optimization_level=0"


def setup_environment(*, fast_compile: bool = False) -> None:
    """Set ENVIRONMENT_DEFAULTS and JAX_COMPILATION_CACHE_DIR where the environment has no
    value of its own; fast_compile=True (tests/conftest.py) adds FAST_COMPILE_XLA_FLAGS to the
    default XLA_FLAGS (a user's own XLA_FLAGS still win)."""
    defaults = dict(ENVIRONMENT_DEFAULTS, JAX_COMPILATION_CACHE_DIR=compilation_cache_dir())
    if fast_compile:
        defaults["XLA_FLAGS"] += " " + FAST_COMPILE_XLA_FLAGS
    for name, value in defaults.items():
        os.environ.setdefault(name, value)


# What mujoco.mjx prints on stdout when its optional Warp back-end is not installed ("Failed to
# import warp: No module named 'warp'", the same for mujoco_warp): not an error here (the JAX
# back-end is the one used), and stdout belongs to a command's own output.
MJX_NOTICE = re.compile(r"^Failed to import (mujoco_)?warp\b")


@contextlib.contextmanager
def filtered_stdout(pattern: re.Pattern = MJX_NOTICE):
    """Run the block with stdout captured, then write back every line that does not match
    `pattern` (e.g. `with filtered_stdout(): from mujoco import mjx`)."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            yield
    finally:
        kept = [line for line in buf.getvalue().splitlines(keepends=True) if not pattern.match(line)]
        if kept:
            sys.stdout.write("".join(kept))
