"""AdamW over pytrees, with decoupled weight decay exactly as `torch.optim.AdamW`.

One update with gradient g at (1-based) step t, learning rate lr = schedule(t - 1):
    p  <- p * (1 - lr * wd)                       (only where decay_mask is True)
    m  <- b1 * m + (1 - b1) * g
    v  <- b2 * v + (1 - b2) * g**2
    p  <- p - (lr / (1 - b1**t)) * m / (sqrt(v) / sqrt(1 - b2**t) + eps)
If `clip_norm` is set, g is first scaled to global norm <= clip_norm (torch
`clip_grad_norm_` semantics). Moments and the update are float32 even when params are bf16;
the new params are cast back to their own dtype.

The state is a plain pytree (checkpointable as .npz):
    {'step': int32 scalar (updates done), 'mu': tree like params (float32),
     'nu': tree like params (float32)}
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from cfgdp_jax.config import ConfigError
from cfgdp_jax.optim.clip import clip_by_global_norm, global_norm
from cfgdp_jax.optim.schedules import constant

PyTree = Any


class Optimizer(NamedTuple):
    """`init(params) -> state`; `update(grads, state, params) -> (params, state, stats)`.

    Unpacks as a pair: `init_fn, update_fn = adamw(...)`. `stats` = {'lr': float32 scalar used
    for this update, 'grad_norm': float32 global norm of the gradient before clipping}.
    """

    init: Callable[[PyTree], dict]
    update: Callable[[PyTree, dict, PyTree], tuple[PyTree, dict, dict]]


def default_decay_mask(params: PyTree) -> PyTree:
    """True for leaves with ndim >= 2 (weight matrices / kernels), False for biases, norm
    scales and other vectors: the usual "no decay on biases and norms" rule (minGPT, ACT's
    DETR). Pass as `decay_mask=default_decay_mask`."""
    return jax.tree_util.tree_map(lambda x: jnp.ndim(x) >= 2, params)


def adamw(lr: float | Callable, *, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8,
          weight_decay: float = 1e-2, decay_mask: Callable[[PyTree], PyTree] | None = None,
          clip_norm: float | None = None) -> Optimizer:
    """AdamW (torch defaults). `lr` is a float or a schedule `step -> lr` (optim.schedules).

    decay_mask: `params -> pytree of bool` (same structure, Python or JAX bools); weight decay
    applies only where True. None: decay every leaf (torch's behaviour for a single group, which
    the reference Diffusion Policy uses).
    clip_norm: None (no clipping) or the max global gradient norm (> 0).
    """
    if not callable(lr):
        if not lr >= 0:
            raise ConfigError(f"lr={lr}: must be >= 0")
        schedule = constant(float(lr))
    else:
        schedule = lr
    for name, v in (("b1", b1), ("b2", b2)):
        if not 0.0 <= v < 1.0:
            raise ConfigError(f"{name}={v}: must be in [0, 1)")
    if not eps > 0:
        raise ConfigError(f"eps={eps}: must be > 0")
    if not weight_decay >= 0:
        raise ConfigError(f"weight_decay={weight_decay}: must be >= 0")
    if clip_norm is not None and not clip_norm > 0:
        raise ConfigError(f"clip_norm={clip_norm}: must be > 0 or None")

    def init(params: PyTree) -> dict:
        zeros = lambda p: jnp.zeros(jnp.shape(p), jnp.float32)  # noqa: E731
        return {"step": jnp.zeros((), jnp.int32),
                "mu": jax.tree_util.tree_map(zeros, params),
                "nu": jax.tree_util.tree_map(zeros, params)}

    def update(grads: PyTree, state: dict, params: PyTree) -> tuple[PyTree, dict, dict]:
        step = state["step"]
        lr_t = jnp.asarray(schedule(step), jnp.float32)
        if clip_norm is not None:
            grads, gnorm = clip_by_global_norm(grads, clip_norm)
        else:
            gnorm = global_norm(grads)
        t = (step + 1).astype(jnp.float32)
        bc1 = 1.0 - jnp.float32(b1) ** t
        bc2 = 1.0 - jnp.float32(b2) ** t
        if decay_mask is None:
            mask = jax.tree_util.tree_map(lambda _: True, params)
        else:
            mask = decay_mask(params)

        def leaf(p, g, m, v, dm):
            p32 = p.astype(jnp.float32)
            g32 = g.astype(jnp.float32)
            p32 = p32 * jnp.where(dm, 1.0 - lr_t * weight_decay, 1.0)
            m = b1 * m + (1.0 - b1) * g32
            v = b2 * v + (1.0 - b2) * g32 * g32
            denom = jnp.sqrt(v) / jnp.sqrt(bc2) + eps
            p32 = p32 - (lr_t / bc1) * m / denom
            return p32.astype(p.dtype), m, v

        treedef = jax.tree_util.tree_structure(params)
        flat_p = treedef.flatten_up_to(params)
        flat_g = treedef.flatten_up_to(grads)
        flat_m = treedef.flatten_up_to(state["mu"])
        flat_v = treedef.flatten_up_to(state["nu"])
        flat_d = treedef.flatten_up_to(mask)
        out = [leaf(*a) for a in zip(flat_p, flat_g, flat_m, flat_v, flat_d)]
        new_params = treedef.unflatten([o[0] for o in out])
        new_state = {"step": step + 1,
                     "mu": treedef.unflatten([o[1] for o in out]),
                     "nu": treedef.unflatten([o[2] for o in out])}
        return new_params, new_state, {"lr": lr_t, "grad_norm": gnorm}

    return Optimizer(init, update)
