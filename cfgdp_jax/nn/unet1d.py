"""The 1-D conditional U-Net with FiLM of Diffusion Policy (Chi et al.), in pure JAX.

Architecturally the reference's `ConditionalUnet1D` (real-stanford/diffusion_policy,
diffusion_policy/model/diffusion/conditional_unet1d.py) without local conditioning, written
channels-last:

- step encoder: sinusoidal(d) -> Linear(d, 4d) -> Mish -> Linear(4d, d); the FiLM condition is
  concat([step_embedding, global_cond]) of size d + global_cond_dim.
- residual block (in -> out): Conv1dBlock(in, out) -> FiLM -> Conv1dBlock(out, out), plus the
  input through a 1x1 conv when in != out. Conv1dBlock = Conv1d(k, pad k//2) -> GroupNorm
  (n_groups) -> Mish. FiLM: Mish -> Linear(cond, 2*out) -> (scale, bias), out = scale*h + bias
  (or Linear(cond, out) added, when cond_predict_scale=False).
- down path per level: two residual blocks, then Conv1d(k=3, s=2, p=1) except at the last
  level; two mid blocks at the widest level; up path per level (coarse to fine, one fewer than
  the down levels): concat skip, two residual blocks, ConvTranspose1d(k=4, s=2, p=1);
  final Conv1dBlock(d0, d0, k) (8 groups, as the reference hard-codes) -> Conv1d(d0, input, 1).

The horizon must be divisible by 2 ** (len(down_dims) - 1) (16 works with 3 levels).
Parameter pytree (dicts only): {'step': {'fc1','fc2'}, 'down_i': {'res0','res1'[, 'down']},
'mid_j', 'up_i': {'res0','res1','up'}, 'final': {'block','conv'}}. The settings that are not
visible from shapes (n_groups, the final block's groups) are passed to `unet1d_apply` again;
the defaults match `unet1d_init`'s.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp

from cfgdp_jax.nn.layers import (
    Array, Params, conv1d_apply, conv1d_spec, conv_transpose1d_apply, conv_transpose1d_spec,
    dense_apply, dense_spec, group_norm_apply, group_norm_spec, init_from_spec, mish,
    sinusoidal_embedding,
)

__all__ = [
    "conv1d_block_init", "conv1d_block_apply", "conv1d_block_spec", "cond_res_block_init",
    "cond_res_block_apply", "cond_res_block_spec", "film_global_part", "unet1d_init", "unet1d_apply",
    "unet1d_cond_cache",
]

FINAL_BLOCK_GROUPS = 8  # the reference's final Conv1dBlock uses its default n_groups=8


# ----------------------------------------------------------------------------------------------
# Blocks
# ----------------------------------------------------------------------------------------------


def conv1d_block_spec(in_ch: int, out_ch: int, kernel: int) -> dict:
    """ParamSpecs of Conv1d(k, padding k//2) -> GroupNorm -> Mish: {'conv', 'norm'}."""
    return {"conv": conv1d_spec(in_ch, out_ch, kernel), "norm": group_norm_spec(out_ch)}


def conv1d_block_init(key: Array, in_ch: int, out_ch: int, kernel: int) -> Params:
    """Conv1d(k, padding k//2) -> GroupNorm -> Mish. Params {'conv', 'norm'}."""
    return init_from_spec(key, conv1d_block_spec(in_ch, out_ch, kernel))


def conv1d_block_apply(p: Params, x: Array, *, n_groups: int) -> Array:
    """x `[B, L, in]` -> `[B, L, out]`."""
    return mish(group_norm_apply(p["norm"], conv1d_apply(p["conv"], x), groups=n_groups))


def cond_res_block_spec(in_ch: int, out_ch: int, cond_dim: int, *, kernel: int,
                        cond_predict_scale: bool = True) -> dict:
    """ParamSpecs of ConditionalResidualBlock1D: {'block0', 'block1', 'film'[, 'residual']}."""
    p = {
        "block0": conv1d_block_spec(in_ch, out_ch, kernel),
        "block1": conv1d_block_spec(out_ch, out_ch, kernel),
        "film": dense_spec(cond_dim, 2 * out_ch if cond_predict_scale else out_ch),
    }
    if in_ch != out_ch:
        p["residual"] = conv1d_spec(in_ch, out_ch, 1)
    return p


def cond_res_block_init(key: Array, in_ch: int, out_ch: int, cond_dim: int, *, kernel: int,
                        cond_predict_scale: bool = True) -> Params:
    """ConditionalResidualBlock1D. Params {'block0', 'block1', 'film'[, 'residual']}."""
    return init_from_spec(key, cond_res_block_spec(in_ch, out_ch, cond_dim, kernel=kernel,
                                                   cond_predict_scale=cond_predict_scale))


def film_global_part(p: Params, global_cond: Array, step_dim: int) -> Array:
    """The share of a block's FiLM projection that comes from the global condition:
    mish(global_cond) @ W[step_dim:] + b, `[B, c or 2c]`. Because the FiLM input is
    concat([step_embedding, global_cond]) and Mish is elementwise, FiLM(cond) =
    mish(step_embedding) @ W[:step_dim] + film_global_part: the part that does not change
    over the denoising steps of one sample call."""
    w = p["film"]["w"]
    y = jnp.matmul(mish(global_cond), w[step_dim:].astype(global_cond.dtype))
    return y + p["film"]["b"].astype(y.dtype) if "b" in p["film"] else y


def cond_res_block_apply(p: Params, x: Array, cond: Array, *, n_groups: int,
                         film_global: Array | None = None) -> Array:
    """x `[B, L, in]`, cond `[B, cond_dim]` -> `[B, L, out]` (FiLM mode read from shapes).

    With `film_global` (film_global_part of the global condition), `cond` is the step
    embedding alone `[B, step_dim]` and the FiLM projection is its share plus film_global."""
    out = conv1d_block_apply(p["block0"], x, n_groups=n_groups)
    c = out.shape[-1]
    if film_global is None:
        embed = dense_apply(p["film"], mish(cond))
    else:
        w = p["film"]["w"][:cond.shape[-1]]
        embed = jnp.matmul(mish(cond), w.astype(cond.dtype)) + film_global.astype(cond.dtype)
    embed = embed.astype(out.dtype)  # [B, c] or [B, 2c]
    if embed.shape[-1] == 2 * c:
        scale, bias = embed[:, :c], embed[:, c:]
        out = scale[:, None, :] * out + bias[:, None, :]
    else:
        out = out + embed[:, None, :]
    out = conv1d_block_apply(p["block1"], out, n_groups=n_groups)
    res = conv1d_apply(p["residual"], x) if "residual" in p else x
    return out + res


# ----------------------------------------------------------------------------------------------
# U-Net
# ----------------------------------------------------------------------------------------------


def unet1d_init(key: Array, input_dim: int, global_cond_dim: int, *,
                down_dims: Sequence[int] = (256, 512, 1024), kernel_size: int = 5,
                n_groups: int = 8, step_embed_dim: int = 128,
                cond_predict_scale: bool = True) -> Params:
    """Parameters of the conditional U-Net (float32, PyTorch default initialisation).

    input_dim: action dimension; global_cond_dim: size of the observation feature (0 for none).
    """
    down_dims = tuple(int(d) for d in down_dims)
    if not down_dims:
        raise ValueError("unet1d_init: down_dims must not be empty")
    for d in down_dims:
        if d <= 0 or d % n_groups:
            raise ValueError(f"unet1d_init: n_groups={n_groups} must divide every width in "
                             f"down_dims={down_dims}")
    if down_dims[0] % FINAL_BLOCK_GROUPS:
        raise ValueError(f"unet1d_init: down_dims[0]={down_dims[0]} must be divisible by 8 "
                         f"(the final Conv1dBlock's groups)")
    if step_embed_dim < 4 or step_embed_dim % 2:
        raise ValueError(f"unet1d_init: step_embed_dim={step_embed_dim} must be even and >= 4")
    if global_cond_dim < 0:
        raise ValueError(f"unet1d_init: global_cond_dim={global_cond_dim} must be >= 0")
    cond_dim = step_embed_dim + global_cond_dim
    all_dims = (input_dim,) + down_dims
    in_out = list(zip(all_dims[:-1], all_dims[1:]))
    n_lvl = len(in_out)

    def res(i: int, o: int) -> dict:
        return cond_res_block_spec(i, o, cond_dim, kernel=kernel_size,
                                   cond_predict_scale=cond_predict_scale)

    p: dict = {"step": {"fc1": dense_spec(step_embed_dim, 4 * step_embed_dim),
                        "fc2": dense_spec(4 * step_embed_dim, step_embed_dim)}}
    for i, (di, do) in enumerate(in_out):
        lvl = {"res0": res(di, do), "res1": res(do, do)}
        if i < n_lvl - 1:
            lvl["down"] = conv1d_spec(do, do, 3)
        p[f"down_{i}"] = lvl
    mid = down_dims[-1]
    p["mid_0"] = res(mid, mid)
    p["mid_1"] = res(mid, mid)
    for i, (di, do) in enumerate(reversed(in_out[1:])):
        p[f"up_{i}"] = {"res0": res(2 * do, di), "res1": res(di, di),
                        "up": conv_transpose1d_spec(di, di, 4)}
    d0 = down_dims[0]
    p["final"] = {"block": conv1d_block_spec(d0, d0, kernel_size),
                  "conv": conv1d_spec(d0, input_dim, 1)}
    return init_from_spec(key, p)


def _num_levels(p: Params) -> tuple[int, int]:
    n_down = sum(1 for k in p if k.startswith("down_"))
    n_up = sum(1 for k in p if k.startswith("up_"))
    return n_down, n_up


def _res_blocks(p: Params) -> list[tuple[str, ...]]:
    """Paths of every conditional residual block, in the order unet1d_apply runs them."""
    n_down, n_up = _num_levels(p)
    return ([(f"down_{i}", r) for i in range(n_down) for r in ("res0", "res1")] + [("mid_0",), ("mid_1",)]
            + [(f"up_{i}", r) for i in range(n_up) for r in ("res0", "res1")])


def _at(tree: Params, path: tuple[str, ...]) -> Params:
    for k in path:
        tree = tree[k]
    return tree


def unet1d_cond_cache(p: Params, global_cond: Array) -> dict:
    """What the sampler computes once per call instead of once per denoising step: every
    block's film_global_part of `global_cond` `[B, global_cond_dim]` (in its dtype). Pass it
    to unet1d_apply as `cond_cache` with global_cond=None; the result equals the uncached
    call up to float summation order. {"blocks": [film_global per block in run order]}."""
    step_dim = p["step"]["fc1"]["w"].shape[0]
    cond_dim = p["down_0"]["res0"]["film"]["w"].shape[0]
    if global_cond.ndim != 2 or global_cond.shape[1] != cond_dim - step_dim:
        raise ValueError(f"unet1d_cond_cache: global_cond has shape {global_cond.shape}, "
                         f"expected (B, {cond_dim - step_dim})")
    return {"blocks": [film_global_part(_at(p, path), global_cond, step_dim) for path in _res_blocks(p)]}


def unet1d_apply(p: Params, x: Array, k: Array | int | float, global_cond: Array | None, *,
                 n_groups: int = 8, cond_cache: dict | None = None) -> Array:
    """Predict the noise (or sample) for a noisy action sequence.

    x: `[B, horizon, input_dim]` noisy actions; k: diffusion step, `[B]` or a scalar (int or
    float); global_cond: `[B, global_cond_dim]` (None only if initialised with 0, or when
    `cond_cache` = unet1d_cond_cache(p, global_cond) is given instead).
    Returns `[B, horizon, input_dim]` in x's dtype. Compute dtype is x's dtype (cast x and
    params to bfloat16 for bf16 compute; group norm statistics stay float32).
    """
    if x.ndim != 3:
        raise ValueError(f"unet1d_apply: expected x [B, horizon, input_dim], got {x.shape}")
    b, horizon, _ = x.shape
    n_down, n_up = _num_levels(p)
    if horizon % (2 ** (n_down - 1)):
        raise ValueError(f"unet1d_apply: horizon={horizon} must be divisible by "
                         f"2**{n_down - 1} for {n_down} levels")
    dtype = x.dtype
    k = jnp.broadcast_to(jnp.asarray(k), (b,)) if jnp.ndim(k) == 0 else jnp.asarray(k)
    if k.shape != (b,):
        raise ValueError(f"unet1d_apply: k has shape {k.shape}, expected ({b},) or scalar")
    step_dim = p["step"]["fc1"]["w"].shape[0]
    h = sinusoidal_embedding(k, step_dim).astype(dtype)
    h = dense_apply(p["step"]["fc2"], mish(dense_apply(p["step"]["fc1"], h)))
    cond_dim = p["down_0"]["res0"]["film"]["w"].shape[0]
    blocks = iter([None] * len(_res_blocks(p)) if cond_cache is None else cond_cache["blocks"])
    if cond_cache is not None:
        if global_cond is not None:
            raise ValueError("unet1d_apply: give global_cond or cond_cache, not both")
        if len(cond_cache["blocks"]) != len(_res_blocks(p)):
            raise ValueError(f"unet1d_apply: cond_cache has {len(cond_cache['blocks'])} blocks, "
                             f"the model {len(_res_blocks(p))}")
    elif global_cond is not None:
        if global_cond.shape != (b, cond_dim - step_dim):
            raise ValueError(f"unet1d_apply: global_cond has shape {global_cond.shape}, "
                             f"expected ({b}, {cond_dim - step_dim})")
        h = jnp.concatenate([h, global_cond.astype(dtype)], axis=-1)
    elif cond_dim != step_dim:
        raise ValueError(f"unet1d_apply: global_cond is None but the model expects "
                         f"{cond_dim - step_dim} condition features")
    cond = h

    out = x
    skips = []
    for i in range(n_down):
        lvl = p[f"down_{i}"]
        out = cond_res_block_apply(lvl["res0"], out, cond, n_groups=n_groups, film_global=next(blocks))
        out = cond_res_block_apply(lvl["res1"], out, cond, n_groups=n_groups, film_global=next(blocks))
        skips.append(out)
        if "down" in lvl:
            out = conv1d_apply(lvl["down"], out, stride=2, padding=1)
    out = cond_res_block_apply(p["mid_0"], out, cond, n_groups=n_groups, film_global=next(blocks))
    out = cond_res_block_apply(p["mid_1"], out, cond, n_groups=n_groups, film_global=next(blocks))
    for i in range(n_up):
        lvl = p[f"up_{i}"]
        out = jnp.concatenate([out, skips.pop()], axis=-1)
        out = cond_res_block_apply(lvl["res0"], out, cond, n_groups=n_groups, film_global=next(blocks))
        out = cond_res_block_apply(lvl["res1"], out, cond, n_groups=n_groups, film_global=next(blocks))
        out = conv_transpose1d_apply(lvl["up"], out, stride=2, padding=1)
    out = conv1d_block_apply(p["final"]["block"], out, n_groups=FINAL_BLOCK_GROUPS)
    return conv1d_apply(p["final"]["conv"], out).astype(dtype)
