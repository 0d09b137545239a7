"""Global-norm gradient clipping over pytrees (as `torch.nn.utils.clip_grad_norm_`)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

PyTree = Any


def global_norm(tree: PyTree) -> jnp.ndarray:
    """sqrt(sum over all leaves of sum(x**2)), computed in float32; a float32 scalar.

    An empty tree has norm 0.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return jnp.zeros((), jnp.float32)
    sq = [jnp.sum(jnp.square(jnp.asarray(x, jnp.float32))) for x in leaves]
    return jnp.sqrt(sum(sq[1:], sq[0]))


def clip_by_global_norm(tree: PyTree, max_norm: float) -> tuple[PyTree, jnp.ndarray]:
    """Scale `tree` so its global norm is at most `max_norm`; return (clipped tree, norm before).

    As torch: scale = min(1, max_norm / (norm + 1e-6)), so a tree already inside the ball is
    returned unchanged (bit for bit). Leaves keep their dtypes.
    """
    norm = global_norm(tree)
    scale = jnp.minimum(1.0, max_norm / (norm + 1e-6))
    clipped = jax.tree_util.tree_map(lambda x: (x * scale).astype(x.dtype), tree)
    return clipped, norm
