"""Learning-rate schedules: pure functions `step -> lr`, traceable under `jax.jit`.

`step` is the 0-based number of optimiser updates already applied (the AdamW state's `step`
before it is incremented), exactly as torch's `LambdaLR` sees it in the reference
diffusion_policy loop (`optimizer.step()` then `lr_scheduler.step()`): the first update uses
`schedule(0)`. All schedules accept a Python int or an int/float JAX scalar and return a float32
JAX scalar (units: the same as `base_lr`, i.e. parameter units per gradient unit).
"""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp

from cfgdp_jax.config import ConfigError

Schedule = Callable[[object], jnp.ndarray]


def _check(name: str, value: float, *, allow_zero: bool = True) -> None:
    if not (value >= 0 if allow_zero else value > 0) or value != value:
        raise ConfigError(f"{name}={value}: must be {'>= 0' if allow_zero else '> 0'}")


def constant(lr: float) -> Schedule:
    """A constant learning rate `lr` (>= 0)."""
    _check("lr", lr)

    def schedule(step) -> jnp.ndarray:
        del step
        return jnp.asarray(lr, jnp.float32)

    return schedule


def linear_warmup(base_lr: float, warmup_steps: int) -> Schedule:
    """`base_lr * step / warmup_steps` for `step < warmup_steps`, then `base_lr` (the
    `train.lr_schedule=constant` of training/train.py).

    As diffusers' `get_constant_schedule_with_warmup`; `warmup_steps = 0` is a constant.
    """
    _check("base_lr", base_lr)
    _check("warmup_steps", warmup_steps)
    w = max(1, warmup_steps)

    def schedule(step) -> jnp.ndarray:
        s = jnp.asarray(step)
        return jnp.where(s < warmup_steps, base_lr * s / w, base_lr).astype(jnp.float32)

    return schedule


def warmup_cosine(base_lr: float, warmup_steps: int, total_steps: int,
                  final_lr: float = 0.0) -> Schedule:
    """Linear warmup from 0 to `base_lr` over `warmup_steps`, then half a cosine to `final_lr`.

    With `final_lr = 0` this is diffusers' `get_cosine_schedule_with_warmup` (num_cycles 0.5),
    the `lr_scheduler: cosine` of the reference Diffusion Policy:
        step <  W: base_lr * step / max(1, W)
        step >= W: final_lr + (base_lr - final_lr) * 0.5 * (1 + cos(pi * p)),
                   p = (step - W) / max(1, total_steps - W), clipped to [0, 1].
    The clip keeps lr at `final_lr` after `total_steps` (diffusers would rise again there).
    """
    _check("base_lr", base_lr)
    _check("final_lr", final_lr)
    _check("warmup_steps", warmup_steps)
    _check("total_steps", total_steps, allow_zero=False)
    if warmup_steps > total_steps:
        raise ConfigError(f"warmup_steps={warmup_steps}: must be <= total_steps={total_steps} "
                          "(train.warmup_steps vs train.num_steps)")
    w = float(warmup_steps)
    span = float(max(1, total_steps - warmup_steps))

    def schedule(step) -> jnp.ndarray:
        s = jnp.asarray(step, jnp.float32)
        warm = base_lr * s / max(1.0, w)
        p = jnp.clip((s - w) / span, 0.0, 1.0)
        cos = final_lr + (base_lr - final_lr) * 0.5 * (1.0 + jnp.cos(jnp.pi * p))
        return jnp.where(s < w, warm, cos).astype(jnp.float32)

    return schedule
