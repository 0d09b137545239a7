"""Exponential moving average of parameters (the reference diffusion_policy `EMAModel`)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

PyTree = Any


def ema_decay(step, *, update_after_step: int = 0, inv_gamma: float = 1.0, power: float = 0.75,
              min_value: float = 0.0, max_value: float = 0.9999) -> jnp.ndarray:
    """The EMA decay for the EMA update number `step` (0-based: EMA updates done before it).

    Exactly `EMAModel.get_decay(optimization_step)` of the reference (defaults = its config):
        s = max(0, step - update_after_step - 1)
        decay = 0                                              if s <= 0
                clip(1 - (1 + s / inv_gamma) ** -power, min_value, max_value)   otherwise
    So the first `update_after_step + 2` updates copy the parameters (decay 0). Traceable:
    `step` may be a Python int or a JAX integer scalar; returns a float32 scalar.
    """
    s = jnp.maximum(0.0, jnp.asarray(step, jnp.float32) - update_after_step - 1)
    value = 1.0 - (1.0 + s / inv_gamma) ** (-power)
    value = jnp.clip(value, min_value, max_value)
    return jnp.where(s <= 0, 0.0, value).astype(jnp.float32)


def ema_init(params: PyTree) -> PyTree:
    """A copy of `params` to start the average from (float32 leaves stay float32)."""
    return jax.tree_util.tree_map(jnp.array, params)


def ema_update(ema_params: PyTree, params: PyTree, decay) -> PyTree:
    """ema <- decay * ema + (1 - decay) * params, leafwise, in the EMA leaves' dtype.

    Integer leaves (counters, if any) are copied from `params`, like the reference copies
    parameters that do not require gradients.
    """
    decay = jnp.asarray(decay, jnp.float32)

    def one(e, p):
        if not jnp.issubdtype(e.dtype, jnp.floating):
            return jnp.asarray(p, e.dtype)
        e32 = e.astype(jnp.float32)
        return (decay * e32 + (1.0 - decay) * p.astype(jnp.float32)).astype(e.dtype)

    return jax.tree_util.tree_map(one, ema_params, params)
