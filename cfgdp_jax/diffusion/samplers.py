"""DDIM and DDPM reverse steps (epsilon prediction) and the jitted sampling loop.

The formulas are those of diffusers' DDIMScheduler (eta = 0) and DDPMScheduler, which the
reference Diffusion Policy uses (`num_train_timesteps 100, squaredcos_cap_v2, clip_sample True,
set_alpha_to_one True, steps_offset 0, prediction_type epsilon`). `k` is a diffusion step index
0 .. N-1 (scalar or [B] int); tensors x are [B, ...] (e.g. [B, horizon, action_dim]).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax.config import ConfigError
from cfgdp_jax.diffusion.schedule import NoiseSchedule, bcast_rows

SAMPLERS = ("ddim", "ddpm")
VARIANCE_TYPES = ("fixed_small", "fixed_large")

EpsFn = Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray]


def ddim_timesteps(num_train_steps: int, num_inference_steps: int) -> np.ndarray:
    """diffusers DDIM 'leading' spacing, steps_offset 0: arange(n) * (N // n), descending.

    100 / 10 -> [90, 80, ..., 0]; 100 / 8 -> [84, 72, ..., 0]. Returns int32 [n]. The step
    after timesteps[i] is timesteps[i] - N // n (negative after the last).
    """
    if not 1 <= num_inference_steps <= num_train_steps:
        raise ConfigError(f"num_inference_steps={num_inference_steps}: must be in "
                          f"[1, num_train_steps={num_train_steps}]")
    ratio = num_train_steps // num_inference_steps
    return (np.arange(num_inference_steps) * ratio)[::-1].astype(np.int32)


def _abar(sched: NoiseSchedule, k, *, final: float) -> jnp.ndarray:
    """alphas_cumprod[k] for k >= 0, `final` for k < 0 (k int scalar or [B])."""
    k = jnp.asarray(k, jnp.int32)
    return jnp.where(k >= 0, sched.alphas_cumprod[jnp.maximum(k, 0)], jnp.float32(final))


def ddim_step(sched: NoiseSchedule, eps: jnp.ndarray, k, k_prev, x_k: jnp.ndarray, *,
              clip_sample: bool = True, clip_range: float = 1.0,
              set_alpha_to_one: bool = True) -> jnp.ndarray:
    """One deterministic DDIM update (eta = 0) from step k to k_prev (< k; < 0 means "to x_0").

        x0_hat = (x_k - sqrt(1 - abar_k) eps) / sqrt(abar_k), clipped to +-clip_range if asked
        x_prev = sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev) eps
    The direction term uses the unclipped eps (diffusers' use_clipped_model_output=False).
    abar_prev for k_prev < 0 is 1.0 with set_alpha_to_one (the reference config), else abar[0].
    """
    final = 1.0 if set_alpha_to_one else sched.alphas_cumprod[0]
    ab_t = bcast_rows(_abar(sched, k, final=final), x_k)
    ab_p = bcast_rows(_abar(sched, k_prev, final=final), x_k)
    x32, e32 = x_k.astype(jnp.float32), eps.astype(jnp.float32)
    x0 = (x32 - jnp.sqrt(1.0 - ab_t) * e32) / jnp.sqrt(ab_t)
    if clip_sample:
        x0 = jnp.clip(x0, -clip_range, clip_range)
    x_prev = jnp.sqrt(ab_p) * x0 + jnp.sqrt(1.0 - ab_p) * e32
    return x_prev.astype(x_k.dtype)


def ddpm_mean_var(sched: NoiseSchedule, eps: jnp.ndarray, k, x_k: jnp.ndarray, *,
                  clip_sample: bool = True, clip_range: float = 1.0,
                  variance_type: str = "fixed_small") -> tuple[jnp.ndarray, jnp.ndarray]:
    """Mean and variance of p(x_{k-1} | x_k) (DDPM posterior with the predicted x_0).

        a_t = abar_k / abar_{k-1} (abar_{-1} = 1), b_t = 1 - a_t
        mean = sqrt(abar_{k-1}) b_t / (1 - abar_k) x0_hat + sqrt(a_t) (1 - abar_{k-1}) / (1 - abar_k) x_k
        var  = (1 - abar_{k-1}) / (1 - abar_k) b_t   (fixed_small, clamped >= 1e-20) or b_t (fixed_large)
        var  = 0 at k = 0.
    Returns (mean like x_k in float32, var broadcastable to x_k, float32).
    """
    if variance_type not in VARIANCE_TYPES:
        raise ConfigError(f"variance_type={variance_type!r}: unknown (choose from "
                          f"{', '.join(VARIANCE_TYPES)})")
    k = jnp.asarray(k, jnp.int32)
    ab_t = bcast_rows(_abar(sched, k, final=1.0), x_k)
    ab_p = bcast_rows(_abar(sched, k - 1, final=1.0), x_k)
    a_t = ab_t / ab_p
    b_t = 1.0 - a_t
    x32, e32 = x_k.astype(jnp.float32), eps.astype(jnp.float32)
    x0 = (x32 - jnp.sqrt(1.0 - ab_t) * e32) / jnp.sqrt(ab_t)
    if clip_sample:
        x0 = jnp.clip(x0, -clip_range, clip_range)
    mean = (jnp.sqrt(ab_p) * b_t / (1.0 - ab_t)) * x0 + (jnp.sqrt(a_t) * (1.0 - ab_p) / (1.0 - ab_t)) * x32
    if variance_type == "fixed_small":
        var = jnp.maximum((1.0 - ab_p) / (1.0 - ab_t) * b_t, 1e-20)
    else:
        var = b_t
    var = jnp.where(bcast_rows(k, x_k) > 0, var, 0.0)
    return mean, var


def ddpm_step(sched: NoiseSchedule, eps: jnp.ndarray, k, x_k: jnp.ndarray, key: jax.Array, *,
              clip_sample: bool = True, clip_range: float = 1.0,
              variance_type: str = "fixed_small") -> jnp.ndarray:
    """One ancestral DDPM update x_k -> x_{k-1} = mean + sqrt(var) z, z ~ N(0, I) (no noise at k=0)."""
    mean, var = ddpm_mean_var(sched, eps, k, x_k, clip_sample=clip_sample, clip_range=clip_range,
                              variance_type=variance_type)
    z = jax.random.normal(key, x_k.shape, jnp.float32)
    return (mean + jnp.sqrt(var) * z).astype(x_k.dtype)


def sample(eps_fn: EpsFn, sched: NoiseSchedule, x_T: jnp.ndarray, key: jax.Array | None, *,
           method: str = "ddim", num_inference_steps: int = 10, clip_sample: bool = True,
           clip_range: float = 1.0, variance_type: str = "fixed_small",
           set_alpha_to_one: bool = True, unroll: int = 1) -> jnp.ndarray:
    """Run the reverse process from x_T [B, ...] to x_0 as one `lax.scan` (jit the caller).

    eps_fn(x_k [B, ...], k int32 scalar) -> eps [B, ...]; it is traced once. For classifier-free
    guidance, eps_fn runs both branches as one batched call and mixes them (guidance.cfg_mix).
    method 'ddim': the `num_inference_steps` steps of `ddim_timesteps` (deterministic; key unused,
    may be None). method 'ddpm': all N = num_train_steps steps N-1 .. 0 (ancestral; key needed).
    unroll: denoising steps per scan iteration (lax.scan's unroll; the same numbers, a larger
    program with fewer loop iterations: on a GPU, fewer kernel-launch gaps between steps).
    """
    if int(unroll) < 1:
        raise ConfigError(f"policy.sampler_unroll={unroll}: must be >= 1")
    n_train = sched.num_train_steps
    if method == "ddim":
        ts = ddim_timesteps(n_train, num_inference_steps)
        prev = ts - (n_train // num_inference_steps)

        def body(x, kk):
            k, kp = kk
            eps = eps_fn(x, k)
            return ddim_step(sched, eps, k, kp, x, clip_sample=clip_sample, clip_range=clip_range,
                             set_alpha_to_one=set_alpha_to_one), None

        x0, _ = jax.lax.scan(body, x_T, (jnp.asarray(ts), jnp.asarray(prev, jnp.int32)), unroll=int(unroll))
        return x0
    if method == "ddpm":
        if key is None:
            raise ConfigError("sampler=ddpm: needs a PRNG key")
        ts = jnp.arange(n_train - 1, -1, -1, dtype=jnp.int32)
        keys = jax.random.split(key, n_train)

        def body(x, kk):
            k, sk = kk
            eps = eps_fn(x, k)
            return ddpm_step(sched, eps, k, x, sk, clip_sample=clip_sample, clip_range=clip_range,
                             variance_type=variance_type), None

        x0, _ = jax.lax.scan(body, x_T, (ts, keys), unroll=int(unroll))
        return x0
    raise ConfigError(f"sampler={method!r}: unknown (choose from {', '.join(SAMPLERS)})")
