"""Classifier-free guidance of CFG-DP: the guidance schedule, the factor lambda(S_t), the eps mix.

One value describes the schedule a run samples with:

    Guidance(lambda_max, s_t0, tau, mode)
    lambda(S_t) = lambda_max * sigmoid((S_t - s_t0) / tau)   (mode "sigmoid"; paper eq. 2, tau = 1)
    lambda(S_t) = lambda_max                                 (mode "constant")

It is resolved once from a run's config (`guidance_from_config`), kept in the run
(policies/api.LoadedRun.guidance, training's TrainFns.guidance) and passed to the policy's
sampler, which returns the lambda it used with the chunk (`sample -> (chunk, lam)`). Guidance
is a pytree: lambda_max, s_t0 and tau are its leaves (traced arguments of a jitted sampler, so
a lambda sweep is one vmapped call and a new value compiles nothing); mode is static.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from cfgdp_jax.config import ConfigError, PolicyConfig
from cfgdp_jax.diffusion.schedule import bcast_rows

GUIDANCE_MODES = ("sigmoid", "constant")


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Guidance:
    """The guidance schedule: lambda_max (>= 0), s_t0 (control steps: where the sigmoid reaches
    lambda_max / 2), tau (> 0, control steps: the sigmoid's temperature), mode (static)."""

    lambda_max: Any
    s_t0: Any
    tau: Any
    mode: str = "sigmoid"

    def __post_init__(self):
        if self.mode not in GUIDANCE_MODES:
            raise ConfigError(f"policy.lambda_mode={self.mode!r}: unknown (choose from "
                              f"{', '.join(GUIDANCE_MODES)})")

    def tree_flatten(self):
        return (self.lambda_max, self.s_t0, self.tau), self.mode

    @classmethod
    def tree_unflatten(cls, mode, leaves):
        return cls(*leaves, mode=mode)

    def replace(self, **changes) -> "Guidance":
        return dataclasses.replace(self, **changes)


def make_guidance(lambda_max: float, s_t0: float, tau: float, mode: str = "sigmoid") -> Guidance:
    """A Guidance of Python floats, checked (ConfigError naming the setting)."""
    if not lambda_max >= 0:
        raise ConfigError(f"policy.lambda_max={lambda_max}: must be >= 0")
    if not tau > 0:
        raise ConfigError(f"policy.tau={tau}: must be > 0")
    if s_t0 is None or not s_t0 >= 0:
        raise ConfigError(f"policy.s_t0={s_t0}: must be a resolved number of steps >= 0")
    return Guidance(float(lambda_max), float(s_t0), float(tau), mode)


def guidance_from_config(pc: PolicyConfig) -> Guidance:
    """The Guidance of a resolved policy config (policy.s_t0 filled in: training's
    resolve_config, or a run's saved config)."""
    if pc.s_t0 is None:
        raise ConfigError("policy.s_t0: unresolved (training's resolve_config fills it in from the "
                          "train split: policy.s_t0_fraction x the mean train episode length)")
    return make_guidance(pc.lambda_max, pc.s_t0, pc.tau, pc.lambda_mode)


def guidance_lambda(s_t, guidance: Guidance) -> jnp.ndarray:
    """lambda(S_t) of `guidance` (module docstring). s_t: the timestep count S_t (control steps
    since episode start), scalar or [B], any numeric dtype. Returns float32 with s_t's shape."""
    s = jnp.asarray(s_t, jnp.float32)
    if guidance.mode == "constant":
        return jnp.full(s.shape, guidance.lambda_max, jnp.float32)
    return (guidance.lambda_max * jax.nn.sigmoid((s - guidance.s_t0) / guidance.tau)).astype(jnp.float32)


def cfg_mix(eps_cond: jnp.ndarray, eps_uncond: jnp.ndarray, lam) -> jnp.ndarray:
    """eps* = lam * eps_cond + (1 - lam) * eps_uncond (paper eq. 1).

    eps_cond, eps_uncond: [B, horizon, dim]; lam: scalar or [B] (one factor per batch row).
    """
    lam = bcast_rows(jnp.asarray(lam, jnp.float32), eps_cond)
    out = lam * eps_cond.astype(jnp.float32) + (1.0 - lam) * eps_uncond.astype(jnp.float32)
    return out.astype(eps_cond.dtype)
