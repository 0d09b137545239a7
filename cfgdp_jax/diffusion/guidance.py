"""Classifier-free guidance of CFG-DP: the guidance factor lambda(S_t) and the eps mix."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cfgdp_jax.config import ConfigError
from cfgdp_jax.diffusion.schedule import bcast_rows

GUIDANCE_MODES = ("sigmoid", "constant")


def guidance_lambda(s_t, *, lambda_max: float = 1.1, s_t0: float, tau: float = 1.0,
                    mode: str = "sigmoid") -> jnp.ndarray:
    """lambda = lambda_max * sigmoid((S_t - S_t0) / tau)  (paper eq. 2 with tau = 1).

    s_t: the timestep count S_t (control steps since episode start), scalar or [B], any
    numeric dtype; s_t0: the step where guidance reaches lambda_max / 2; tau (> 0, steps):
    the sigmoid's temperature; lambda_max, s_t0 and tau may also be arrays that broadcast
    against s_t (one setting per row, traced: a grid of settings in one compiled call).
    mode 'constant' returns lambda_max for every row.
    Returns float32 with s_t's shape.
    """
    if mode not in GUIDANCE_MODES:
        raise ConfigError(f"guidance mode={mode!r}: unknown (choose from {', '.join(GUIDANCE_MODES)})")
    if isinstance(tau, (int, float)) and not tau > 0:
        raise ConfigError(f"tau={tau}: must be > 0")
    s = jnp.asarray(s_t, jnp.float32)
    if mode == "constant":
        return jnp.broadcast_to(jnp.asarray(lambda_max, jnp.float32), s.shape)
    return (lambda_max * jax.nn.sigmoid((s - s_t0) / tau)).astype(jnp.float32)


def cfg_mix(eps_cond: jnp.ndarray, eps_uncond: jnp.ndarray, lam) -> jnp.ndarray:
    """eps* = lam * eps_cond + (1 - lam) * eps_uncond (paper eq. 1).

    eps_cond, eps_uncond: [B, horizon, dim]; lam: scalar or [B] (one factor per batch row).
    """
    lam = bcast_rows(jnp.asarray(lam, jnp.float32), eps_cond)
    out = lam * eps_cond.astype(jnp.float32) + (1.0 - lam) * eps_uncond.astype(jnp.float32)
    return out.astype(eps_cond.dtype)
