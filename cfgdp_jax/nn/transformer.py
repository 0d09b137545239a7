"""Transformer building blocks in pure JAX (DETR / ACT style), as `init` / `apply` pairs.

Conventions
- Sequences are [B, L, D] (batch, length, model width D). Parameters are nested dicts of
  jnp arrays; nothing holds state.
- Masks are boolean. `key_padding_mask` [B, L_k] is True where a key is PADDING (ignored),
  the PyTorch / ACT `is_pad` convention. `causal=True` lets query i see keys j <= i.
  A query whose keys are all masked attends uniformly over them (finite logits, no NaN).
- Position embeddings follow DETR: they are added to the queries and keys of every
  attention, never to the values, and are passed separately from the content (`pos`).
- Dropout is applied only when a PRNG key is given (`rng=None` means deterministic).
- Stacks (`encoder_*`, `decoder_*`) keep the per-layer parameters stacked along a leading
  axis of size num_layers and run with `lax.scan`, so compile time does not grow with depth;
  stacks of at most UNROLL_MAX_LAYERS layers are unrolled (the same computation without the
  loop's per-iteration copies of the residuals: 12-17 % of ACT's `cpu` training step).
- Linear weights are Xavier-uniform with zero biases, like ACT's `_reset_parameters` (layers.py's
  dense_init uses PyTorch's nn.Linear default instead); they are applied with layers.dense_apply.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cfgdp_jax.nn.layers import dense_apply

Array = jax.Array
Params = dict[str, Any]

# Logit given to masked keys: finite so that a fully masked row gives a uniform softmax, not NaN.
_MASKED_LOGIT = -1e30


# ----------------------------------------------------------------------------------------------
# Basic pieces
# ----------------------------------------------------------------------------------------------


def linear_init(key: Array, d_in: int, d_out: int) -> Params:
    """Xavier-uniform weight [d_in, d_out] and zero bias [d_out]."""
    limit = math.sqrt(6.0 / (d_in + d_out))
    w = jax.random.uniform(key, (d_in, d_out), jnp.float32, -limit, limit)
    return {"w": w, "b": jnp.zeros((d_out,), jnp.float32)}


def linear_apply(params: Params, x: Array) -> Array:
    """x [..., d_in] -> [..., d_out] (layers.dense_apply; the params have its layout)."""
    return dense_apply(params, x)


_GOLDEN32 = 0x9E3779B9  # odd: i -> i * _GOLDEN32 is a bijection of the 32-bit integers


def _fmix32(h: Array) -> Array:
    """MurmurHash3's 32-bit finaliser: a bijection of uint32 in which every input bit flips
    each output bit with probability ~1/2."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def drop_mask(rng: Array, shape: tuple[int, ...], rate: float) -> Array:
    """Boolean mask of `shape`, each element True (dropped) with probability `rate`
    (to 2^-32), independently of the others.

    Two 32-bit words are drawn from `rng` (a raw or typed key of any implementation); element i
    of the flattened mask is dropped when fmix32(fmix32(i * phi + w0) ^ w1) < rate * 2^32, a
    counter-based hash of the element's index as in SplitMix. `jax.random.bernoulli` draws 32
    random bits per element instead, and on the CPU XLA generates them with a Philox expander
    that is not vectorised: that was a third of ACT's training step (docs/policies.md,
    "Training speed"). The hash is a few integer ops per element that XLA fuses into the
    masking, ~6x cheaper."""
    n = math.prod(shape)
    if n >= 2**32:
        raise ValueError(f"drop_mask: {n} elements in {shape}; at most 2^32 - 1 (32-bit index)")
    w = jax.random.bits(rng, (2,), jnp.uint32)
    i = lax.iota(jnp.uint32, n).reshape(shape)
    h = _fmix32(_fmix32(i * jnp.uint32(_GOLDEN32) + w[0]) ^ w[1])
    return h < jnp.uint32(min(round(rate * 2**32), 2**32 - 1))


def dropout(x: Array, rate: float, rng: Array | None) -> Array:
    """Inverted dropout: zero each element with probability `rate`, scale the rest by 1/(1-rate)
    (masks from `drop_mask`). Identity when `rng` is None or `rate` == 0."""
    if rng is None or rate <= 0.0:
        return x
    return jnp.where(drop_mask(rng, x.shape, rate), 0.0, x / (1.0 - rate)).astype(x.dtype)


def _split(rng: Array | None, n: int) -> list[Array | None]:
    return [None] * n if rng is None else list(jax.random.split(rng, n))


def layer_norm_init(dim: int) -> Params:
    """Scale (ones) and bias (zeros) over the last axis of width `dim`."""
    return {"scale": jnp.ones((dim,), jnp.float32), "bias": jnp.zeros((dim,), jnp.float32)}


def layer_norm_apply(params: Params, x: Array, eps: float = 1e-5) -> Array:
    """(x - mean) / sqrt(var + eps) * scale + bias over the last axis (biased variance, as torch)."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * params["scale"] + params["bias"]


# ----------------------------------------------------------------------------------------------
# Multi-head attention
# ----------------------------------------------------------------------------------------------


def mha_init(key: Array, d_model: int) -> Params:
    """Query, key, value and output projections, each [d_model, d_model] + bias."""
    kq, kk, kv, ko = jax.random.split(key, 4)
    return {
        "q": linear_init(kq, d_model, d_model),
        "k": linear_init(kk, d_model, d_model),
        "v": linear_init(kv, d_model, d_model),
        "out": linear_init(ko, d_model, d_model),
    }


def attention_mask(
    batch: int,
    len_q: int,
    len_k: int,
    key_padding_mask: Array | None = None,
    causal: bool = False,
) -> Array | None:
    """Boolean [B, 1, L_q, L_k] mask, True where query i may attend key j; None if unmasked."""
    if key_padding_mask is None and not causal:
        return None
    valid = jnp.ones((batch, 1, len_q, len_k), bool)
    if key_padding_mask is not None:
        valid = valid & ~key_padding_mask.astype(bool)[:, None, None, :]
    if causal:
        valid = valid & jnp.tril(jnp.ones((len_q, len_k), bool))[None, None]
    return valid


def mha_apply(
    params: Params,
    query: Array,
    key: Array,
    value: Array,
    *,
    num_heads: int,
    key_padding_mask: Array | None = None,
    causal: bool = False,
    dropout_rate: float = 0.0,
    rng: Array | None = None,
    return_weights: bool = False,
) -> Array | tuple[Array, Array]:
    """Scaled dot-product attention with `num_heads` heads.

    query [B, L_q, D], key and value [B, L_k, D] -> [B, L_q, D] (and the attention weights
    [B, heads, L_q, L_k] when `return_weights`). Dropout (when `rng` is given) acts on the
    attention weights, as torch.nn.MultiheadAttention does.
    """
    b, lq, d = query.shape
    lk = key.shape[1]
    if d % num_heads:
        raise ValueError(f"width {d} is not divisible by num_heads={num_heads}")
    dh = d // num_heads
    q = linear_apply(params["q"], query).reshape(b, lq, num_heads, dh)
    k = linear_apply(params["k"], key).reshape(b, lk, num_heads, dh)
    v = linear_apply(params["v"], value).reshape(b, lk, num_heads, dh)
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(dh)
    mask = attention_mask(b, lq, lk, key_padding_mask, causal)
    if mask is not None:
        logits = jnp.where(mask, logits, _MASKED_LOGIT)
    weights = jax.nn.softmax(logits, axis=-1)
    weights_d = dropout(weights, dropout_rate, rng)
    out = jnp.einsum("bhqk,bkhd->bqhd", weights_d, v).reshape(b, lq, d)
    out = linear_apply(params["out"], out)
    return (out, weights) if return_weights else out


# ----------------------------------------------------------------------------------------------
# Feed-forward
# ----------------------------------------------------------------------------------------------


def ffn_init(key: Array, d_model: int, d_ff: int) -> Params:
    """dense(d_model -> d_ff), ReLU, dense(d_ff -> d_model)."""
    k1, k2 = jax.random.split(key)
    return {"fc1": linear_init(k1, d_model, d_ff), "fc2": linear_init(k2, d_ff, d_model)}


def ffn_apply(params: Params, x: Array, dropout_rate: float = 0.0, rng: Array | None = None) -> Array:
    """[..., D] -> [..., D]; dropout on the hidden activations when `rng` is given."""
    h = jax.nn.relu(linear_apply(params["fc1"], x))
    h = dropout(h, dropout_rate, rng)
    return linear_apply(params["fc2"], h)


def _add_pos(x: Array, pos: Array | None) -> Array:
    return x if pos is None else x + pos


# ----------------------------------------------------------------------------------------------
# Encoder and decoder layers
# ----------------------------------------------------------------------------------------------


def encoder_layer_init(key: Array, d_model: int, d_ff: int) -> Params:
    """Self-attention + FFN with two layer norms."""
    ka, kf = jax.random.split(key)
    return {
        "self_attn": mha_init(ka, d_model),
        "ffn": ffn_init(kf, d_model, d_ff),
        "norm1": layer_norm_init(d_model),
        "norm2": layer_norm_init(d_model),
    }


def encoder_layer_apply(
    params: Params,
    x: Array,
    pos: Array | None = None,
    *,
    num_heads: int,
    pre_norm: bool = False,
    key_padding_mask: Array | None = None,
    causal: bool = False,
    dropout_rate: float = 0.0,
    rng: Array | None = None,
) -> Array:
    """One encoder layer, x [B, L, D] -> [B, L, D]; `pos` [B or 1, L, D] is added to q and k.

    Post-norm (default, as ACT/DETR): x = LN(x + SA(x)); x = LN(x + FFN(x)).
    Pre-norm: x = x + SA(LN(x)); x = x + FFN(LN(x)).
    """
    r_attn, r_d1, r_ffn, r_d2 = _split(rng, 4)
    attn = lambda h: mha_apply(  # noqa: E731
        params["self_attn"], _add_pos(h, pos), _add_pos(h, pos), h, num_heads=num_heads,
        key_padding_mask=key_padding_mask, causal=causal, dropout_rate=dropout_rate, rng=r_attn)
    if pre_norm:
        x = x + dropout(attn(layer_norm_apply(params["norm1"], x)), dropout_rate, r_d1)
        h = ffn_apply(params["ffn"], layer_norm_apply(params["norm2"], x), dropout_rate, r_ffn)
        return x + dropout(h, dropout_rate, r_d2)
    x = layer_norm_apply(params["norm1"], x + dropout(attn(x), dropout_rate, r_d1))
    h = ffn_apply(params["ffn"], x, dropout_rate, r_ffn)
    return layer_norm_apply(params["norm2"], x + dropout(h, dropout_rate, r_d2))


def decoder_layer_init(key: Array, d_model: int, d_ff: int) -> Params:
    """Self-attention, cross-attention, FFN and three layer norms."""
    ks, kc, kf = jax.random.split(key, 3)
    return {
        "self_attn": mha_init(ks, d_model),
        "cross_attn": mha_init(kc, d_model),
        "ffn": ffn_init(kf, d_model, d_ff),
        "norm1": layer_norm_init(d_model),
        "norm2": layer_norm_init(d_model),
        "norm3": layer_norm_init(d_model),
    }


def decoder_layer_apply(
    params: Params,
    tgt: Array,
    memory: Array,
    *,
    query_pos: Array | None = None,
    memory_pos: Array | None = None,
    num_heads: int,
    pre_norm: bool = False,
    causal: bool = False,
    tgt_key_padding_mask: Array | None = None,
    memory_key_padding_mask: Array | None = None,
    dropout_rate: float = 0.0,
    rng: Array | None = None,
) -> Array:
    """One decoder layer: tgt [B, L_q, D] attends itself, then memory [B, L_m, D].

    `query_pos` is added to the queries (and self-attention keys), `memory_pos` to the memory
    keys. Post-norm (default) or pre-norm like `encoder_layer_apply`. Returns [B, L_q, D].
    """
    r = _split(rng, 6)
    qpos = lambda h: _add_pos(h, query_pos)  # noqa: E731

    def self_attn(h):
        return mha_apply(params["self_attn"], qpos(h), qpos(h), h, num_heads=num_heads,
                         key_padding_mask=tgt_key_padding_mask, causal=causal,
                         dropout_rate=dropout_rate, rng=r[0])

    def cross_attn(h):
        return mha_apply(params["cross_attn"], qpos(h), _add_pos(memory, memory_pos), memory,
                         num_heads=num_heads, key_padding_mask=memory_key_padding_mask,
                         dropout_rate=dropout_rate, rng=r[1])

    if pre_norm:
        tgt = tgt + dropout(self_attn(layer_norm_apply(params["norm1"], tgt)), dropout_rate, r[2])
        tgt = tgt + dropout(cross_attn(layer_norm_apply(params["norm2"], tgt)), dropout_rate, r[3])
        h = ffn_apply(params["ffn"], layer_norm_apply(params["norm3"], tgt), dropout_rate, r[4])
        return tgt + dropout(h, dropout_rate, r[5])
    tgt = layer_norm_apply(params["norm1"], tgt + dropout(self_attn(tgt), dropout_rate, r[2]))
    tgt = layer_norm_apply(params["norm2"], tgt + dropout(cross_attn(tgt), dropout_rate, r[3]))
    h = ffn_apply(params["ffn"], tgt, dropout_rate, r[4])
    return layer_norm_apply(params["norm3"], tgt + dropout(h, dropout_rate, r[5]))


# ----------------------------------------------------------------------------------------------
# Stacks (lax.scan over stacked layer parameters)
# ----------------------------------------------------------------------------------------------

# Stacks this deep or shallower run their scan unrolled: the `cpu` ACT's 2-layer encoders and
# 1-layer decoder. A rolled loop saves each iteration's residuals for the backward pass through
# dynamic-update-slice copies, which cost more on the CPU than compiling the body twice.
UNROLL_MAX_LAYERS = 2


def _scan_layers(body, carry: Array, stack: Params, rngs: Array | None) -> Array:
    """lax.scan of body over the stack's layers (and their keys), unrolled for shallow stacks."""
    unroll = num_stacked_layers(stack) <= UNROLL_MAX_LAYERS
    carry, _ = jax.lax.scan(body, carry, (stack["layers"], rngs), unroll=unroll)
    return carry


def _stacked_init(layer_init, key: Array, num_layers: int, *args) -> Params:
    if num_layers < 1:
        raise ValueError(f"num_layers={num_layers}: must be >= 1")
    keys = jax.random.split(key, num_layers)
    return jax.vmap(lambda k: layer_init(k, *args))(keys)


def num_stacked_layers(stack_params: Params) -> int:
    """Number of layers in a stack made by `encoder_init` / `decoder_init`."""
    return int(jax.tree_util.tree_leaves(stack_params["layers"])[0].shape[0])


def encoder_init(key: Array, num_layers: int, d_model: int, d_ff: int, final_norm: bool) -> Params:
    """`num_layers` encoder layers stacked on a leading axis, plus a final layer norm if
    `final_norm` (DETR uses one only with pre-norm)."""
    kl, _ = jax.random.split(key)
    p: Params = {"layers": _stacked_init(encoder_layer_init, kl, num_layers, d_model, d_ff)}
    if final_norm:
        p["norm"] = layer_norm_init(d_model)
    return p


def encoder_apply(
    params: Params,
    x: Array,
    pos: Array | None = None,
    *,
    num_heads: int,
    pre_norm: bool = False,
    key_padding_mask: Array | None = None,
    causal: bool = False,
    dropout_rate: float = 0.0,
    rng: Array | None = None,
) -> Array:
    """Run the encoder stack over x [B, L, D] -> [B, L, D] (see `encoder_layer_apply`)."""
    n = num_stacked_layers(params)
    rngs = None if rng is None else jax.random.split(rng, n)

    def body(h, xs):
        lp, r = xs
        h = encoder_layer_apply(lp, h, pos, num_heads=num_heads, pre_norm=pre_norm,
                                key_padding_mask=key_padding_mask, causal=causal,
                                dropout_rate=dropout_rate, rng=r)
        return h, None

    x = _scan_layers(body, x, params, rngs)
    if "norm" in params:
        x = layer_norm_apply(params["norm"], x)
    return x


def decoder_init(key: Array, num_layers: int, d_model: int, d_ff: int) -> Params:
    """`num_layers` decoder layers stacked on a leading axis, plus the final layer norm
    (DETR / ACT always normalise the decoder output)."""
    return {"layers": _stacked_init(decoder_layer_init, key, num_layers, d_model, d_ff),
            "norm": layer_norm_init(d_model)}


def decoder_apply(
    params: Params,
    tgt: Array,
    memory: Array,
    *,
    query_pos: Array | None = None,
    memory_pos: Array | None = None,
    num_heads: int,
    pre_norm: bool = False,
    causal: bool = False,
    memory_key_padding_mask: Array | None = None,
    dropout_rate: float = 0.0,
    rng: Array | None = None,
) -> Array:
    """Run the decoder stack: tgt [B, L_q, D], memory [B, L_m, D] -> normalised [B, L_q, D]."""
    n = num_stacked_layers(params)
    rngs = None if rng is None else jax.random.split(rng, n)

    def body(h, xs):
        lp, r = xs
        h = decoder_layer_apply(lp, h, memory, query_pos=query_pos, memory_pos=memory_pos,
                                num_heads=num_heads, pre_norm=pre_norm, causal=causal,
                                memory_key_padding_mask=memory_key_padding_mask,
                                dropout_rate=dropout_rate, rng=r)
        return h, None

    tgt = _scan_layers(body, tgt, params, rngs)
    return layer_norm_apply(params["norm"], tgt)


# ----------------------------------------------------------------------------------------------
# Position embeddings
# ----------------------------------------------------------------------------------------------


def learned_position_init(key: Array, length: int, dim: int, std: float = 1.0) -> Params:
    """A learned table [length, dim], N(0, std^2) like torch.nn.Embedding."""
    return {"embedding": std * jax.random.normal(key, (length, dim), jnp.float32)}


def sinusoidal_position_1d(length: int, dim: int, base: float = 10000.0) -> np.ndarray:
    """Fixed 1-D table [length, dim] (float32, numpy, a compile-time constant):
    angle(p, j) = p / base^(2 floor(j/2) / dim); even channels sin, odd channels cos
    (the interleaved layout of "Attention is all you need" and ACT's CVAE encoder)."""
    pos = np.arange(length, dtype=np.float64)[:, None]
    j = np.arange(dim)
    angle = pos / np.power(base, 2 * (j // 2) / dim)[None, :]
    table = np.where(j % 2 == 0, np.sin(angle), np.cos(angle))
    return table.astype(np.float32)


def sine_position_2d(
    height: int,
    width: int,
    dim: int,
    temperature: float = 10000.0,
    normalize: bool = True,
    scale: float = 2 * math.pi,
) -> np.ndarray:
    """DETR's fixed 2-D sine embedding of a feature map, [height, width, dim] float32 numpy.

    Rows y = 1..H and columns x = 1..W (optionally normalised to (0, scale]); the first dim/2
    channels encode y, the last dim/2 encode x, each as interleaved sin (even) / cos (odd) of
    coord / temperature^(2 floor(k/2) / (dim/2)). `dim` must be even.
    """
    if dim % 2:
        raise ValueError(f"dim={dim}: the 2-D sine embedding needs an even width")
    n = dim // 2
    y = np.arange(1, height + 1, dtype=np.float64)
    x = np.arange(1, width + 1, dtype=np.float64)
    if normalize:
        eps = 1e-6
        y = y / (y[-1] + eps) * scale
        x = x / (x[-1] + eps) * scale
    k = np.arange(n)
    dim_t = temperature ** (2 * (k // 2) / n)
    py = y[:, None] / dim_t  # [H, n]
    px = x[:, None] / dim_t  # [W, n]
    py = np.where(k % 2 == 0, np.sin(py), np.cos(py))
    px = np.where(k % 2 == 0, np.sin(px), np.cos(px))
    out = np.concatenate(
        [np.broadcast_to(py[:, None, :], (height, width, n)),
         np.broadcast_to(px[None, :, :], (height, width, n))], axis=-1)
    return out.astype(np.float32)
