"""Noise schedules of the DDPM forward process (as diffusers' schedulers).

Index convention: the diffusion step k runs over 0 .. num_train_steps - 1; x_k is x_0 noised
with alpha_bar[k] = prod_{i<=k} (1 - beta_i), so even k = 0 carries a little noise (beta_0).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from cfgdp_jax.config import ConfigError

BETA_KINDS = ("squaredcos_cap_v2", "linear", "scaled_linear")


def _alpha_bar_cos(t: np.ndarray | float) -> np.ndarray:
    """The cosine alpha-bar of Nichol & Dhariwal (2021), t in [0, 1]."""
    return np.cos((np.asarray(t, np.float64) + 0.008) / 1.008 * math.pi / 2) ** 2


def betas_for(kind: str = "squaredcos_cap_v2", num_steps: int = 100, *,
              beta_start: float = 1e-4, beta_end: float = 0.02,
              max_beta: float = 0.999) -> np.ndarray:
    """Betas, float64 [num_steps].

    squaredcos_cap_v2: diffusers' betas_for_alpha_bar, beta_i = min(1 - abar((i+1)/N) /
        abar(i/N), max_beta) with the cosine abar (beta_start / beta_end unused, as in diffusers).
    linear: linspace(beta_start, beta_end, N).
    scaled_linear: linspace(sqrt(beta_start), sqrt(beta_end), N) ** 2.
    """
    if kind not in BETA_KINDS:
        raise ConfigError(f"beta_schedule={kind!r}: unknown (choose from {', '.join(BETA_KINDS)})")
    if not isinstance(num_steps, (int, np.integer)) or num_steps < 1:
        raise ConfigError(f"num_train_steps={num_steps}: must be an integer >= 1")
    n = int(num_steps)
    if kind == "squaredcos_cap_v2":
        i = np.arange(n, dtype=np.float64)
        return np.minimum(1.0 - _alpha_bar_cos((i + 1) / n) / _alpha_bar_cos(i / n), max_beta)
    if kind == "linear":
        return np.linspace(beta_start, beta_end, n, dtype=np.float64)
    return np.linspace(math.sqrt(beta_start), math.sqrt(beta_end), n, dtype=np.float64) ** 2


class NoiseSchedule(NamedTuple):
    """float32 arrays [num_train_steps]: betas, alphas = 1 - betas, alphas_cumprod = cumprod.

    A pytree, so it can be passed into jitted functions (its length is static through shapes).
    """

    betas: jnp.ndarray
    alphas: jnp.ndarray
    alphas_cumprod: jnp.ndarray

    @property
    def num_train_steps(self) -> int:
        return int(self.betas.shape[0])


def make_schedule(num_train_steps: int = 100, kind: str = "squaredcos_cap_v2") -> NoiseSchedule:
    """The schedule, computed in float64 (cumprod included) and stored as float32."""
    betas = betas_for(kind, num_train_steps)
    alphas = 1.0 - betas
    abar = np.cumprod(alphas)
    return NoiseSchedule(jnp.asarray(betas, jnp.float32), jnp.asarray(alphas, jnp.float32),
                         jnp.asarray(abar, jnp.float32))


def bcast_rows(v: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """Reshape v (scalar or [B]) to broadcast against x [B, ...] (appends trailing 1-axes)."""
    v = jnp.asarray(v)
    return v.reshape(v.shape + (1,) * (x.ndim - v.ndim))


def add_noise(sched: NoiseSchedule, x0: jnp.ndarray, noise: jnp.ndarray,
              k: jnp.ndarray) -> jnp.ndarray:
    """x_k = sqrt(abar[k]) x0 + sqrt(1 - abar[k]) noise.

    x0, noise: [B, ...]; k: int [B] (or a scalar), broadcast over x0's trailing dims.
    Returns x_k in x0's dtype.
    """
    abar = bcast_rows(sched.alphas_cumprod[k], x0)
    xk = jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise
    return xk.astype(x0.dtype)
