"""Basic layers as pure `init(key, ...) -> params` / `apply(params, x, ...)` pairs.

Conventions (see docs/nn.md):
- Everything is channels-last: dense inputs are `[..., in]`, sequences `[B, L, C]`, images NHWC.
- Parameters are dicts of `jnp` arrays. Weight layouts are the ones `lax.conv_general_dilated`
  takes directly: dense `w [in, out]`, conv1d `w [k, in, out]` (WIO), conv2d `w [kh, kw, in, out]`
  (HWIO), transposed conv1d `w [k, in, out]` in the *transposed* (PyTorch ConvTranspose1d)
  sense, i.e. `y[n*s - p + j] += x[n] @ w[j]`.
- Initialisation follows PyTorch's defaults so parameter scales match the reference code:
  weights kaiming-uniform with a = sqrt(5), i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)), biases
  U(-1/sqrt(fan_in), 1/sqrt(fan_in)); fan_in = in * prod(kernel) (for ConvTranspose1d PyTorch
  computes fan_in from the weight's dim 1, which is `out * k`; matched here).
- Compute dtype follows the inputs and parameters (cast both to bfloat16 for bf16 compute);
  group-norm statistics, spatial-softmax and the sinusoidal embedding are computed in float32
  (float64 when the inputs are float64, so gradient checks can run in double precision).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

Array = jax.Array
Params = dict[str, Any]

__all__ = [
    "count_params", "torch_uniform", "torch_uniform_spec", "ParamSpec", "init_from_spec",
    "dense_spec", "conv1d_spec", "conv_transpose1d_spec", "conv2d_spec", "group_norm_spec",
    "dense_init", "dense_apply",
    "conv1d_init", "conv1d_apply",
    "conv_transpose1d_init", "conv_transpose1d_apply",
    "conv2d_init", "conv2d_apply",
    "group_norm_init", "group_norm_apply",
    "max_pool2d", "mish", "relu",
    "sinusoidal_embedding",
    "spatial_softmax_init", "spatial_softmax_apply", "spatial_softmax_spec",
]


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------


def count_params(tree: Any) -> int:
    """Total number of scalars in a pytree of arrays (or of `jax.ShapeDtypeStruct`s)."""
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree)))


@dataclass(frozen=True)
class ParamSpec:
    """How to initialise one parameter array: kind 'uniform' (U(-scale, scale)), 'normal'
    (N(0, scale^2)) or 'const' (filled with `scale`), of `shape`, float32."""

    kind: str
    shape: tuple[int, ...]
    scale: float


def torch_uniform_spec(shape: Sequence[int], fan_in: int) -> ParamSpec:
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)): PyTorch's default for weights
    (kaiming_uniform with a = sqrt(5)) and for biases of Linear/Conv layers."""
    return ParamSpec("uniform", tuple(int(d) for d in shape),
                     1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0)


def torch_uniform(key: Array, shape: Sequence[int], fan_in: int,
                  dtype: Any = jnp.float32) -> Array:
    """One array drawn as `torch_uniform_spec` says."""
    spec = torch_uniform_spec(shape, fan_in)
    return jax.random.uniform(key, spec.shape, dtype, -spec.scale, spec.scale)


def _spec_leaves(tree: Any, path: tuple = ()) -> list[tuple[tuple, ParamSpec]]:
    if isinstance(tree, ParamSpec):
        return [(path, tree)]
    if isinstance(tree, dict):
        out = []
        for k in tree:
            out += _spec_leaves(tree[k], path + (k,))
        return out
    raise TypeError(f"init_from_spec: spec trees are dicts of ParamSpec, got {type(tree)}")


def init_from_spec(key: Array, spec: Any) -> Params:
    """Materialise a dict tree of `ParamSpec`s with one uniform and one normal draw in total.

    Drawing every array of a model from a single flat random vector keeps initialisation cheap
    (one PRNG kernel to compile instead of one per parameter shape, which made eager U-Net init
    take ~15 s on this CPU). Works eagerly and under jit/eval_shape.
    """
    leaves = _spec_leaves(spec)
    ku, kn = jax.random.split(key)
    n_u = sum(math.prod(s.shape) for _, s in leaves if s.kind == "uniform")
    n_n = sum(math.prod(s.shape) for _, s in leaves if s.kind == "normal")
    flat = {"uniform": jax.random.uniform(ku, (n_u,), jnp.float32, -1.0, 1.0),
            "normal": jax.random.normal(kn, (n_n,), jnp.float32)}
    if not any(isinstance(v, jax.core.Tracer) for v in flat.values()):
        flat = {k: np.asarray(v) for k, v in flat.items()}  # slice on the host: no compiles
    offset = {"uniform": 0, "normal": 0}
    out: Params = {}
    for path, s in leaves:
        n = math.prod(s.shape)
        if s.kind == "const":
            arr = jnp.full(s.shape, s.scale, jnp.float32)
        elif s.kind in flat:
            o = offset[s.kind]
            arr = jnp.asarray(flat[s.kind][o:o + n].reshape(s.shape) * np.float32(s.scale))
            offset[s.kind] = o + n
        else:
            raise ValueError(f"init_from_spec: unknown ParamSpec kind {s.kind!r} at {path}")
        node = out
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = arr
    return out


def _check_positive(name: str, **vals: int) -> None:
    for k, v in vals.items():
        if not isinstance(v, (int,)) or v <= 0:
            raise ValueError(f"{name}: {k}={v!r} must be a positive int")


def _check_last_dim(name: str, x: Array, expected: int) -> None:
    if x.shape[-1] != expected:
        raise ValueError(f"{name}: input has {x.shape[-1]} channels (shape {x.shape}), "
                         f"parameters expect {expected}")


# ----------------------------------------------------------------------------------------------
# Dense
# ----------------------------------------------------------------------------------------------


def dense_spec(in_dim: int, out_dim: int, *, bias: bool = True) -> dict:
    """ParamSpecs of `dense_init`."""
    _check_positive("dense_init", in_dim=in_dim, out_dim=out_dim)
    p = {"w": torch_uniform_spec((in_dim, out_dim), in_dim)}
    if bias:
        p["b"] = torch_uniform_spec((out_dim,), in_dim)
    return p


def dense_init(key: Array, in_dim: int, out_dim: int, *, bias: bool = True) -> Params:
    """Linear layer (PyTorch nn.Linear init). Params: `w [in, out]`, optional `b [out]`."""
    return init_from_spec(key, dense_spec(in_dim, out_dim, bias=bias))


def dense_apply(p: Params, x: Array) -> Array:
    """y = x @ w + b for x `[..., in]` -> `[..., out]`."""
    _check_last_dim("dense_apply", x, p["w"].shape[0])
    y = jnp.matmul(x, p["w"].astype(x.dtype))
    if "b" in p:
        y = y + p["b"].astype(y.dtype)
    return y


# ----------------------------------------------------------------------------------------------
# Convolutions
# ----------------------------------------------------------------------------------------------


def conv1d_spec(in_ch: int, out_ch: int, kernel: int, *, bias: bool = True) -> dict:
    """ParamSpecs of `conv1d_init`."""
    _check_positive("conv1d_init", in_ch=in_ch, out_ch=out_ch, kernel=kernel)
    fan_in = in_ch * kernel
    p = {"w": torch_uniform_spec((kernel, in_ch, out_ch), fan_in)}
    if bias:
        p["b"] = torch_uniform_spec((out_ch,), fan_in)
    return p


def conv1d_init(key: Array, in_ch: int, out_ch: int, kernel: int, *, bias: bool = True) -> Params:
    """1-D convolution (PyTorch nn.Conv1d init). Params: `w [k, in, out]`, optional `b [out]`."""
    return init_from_spec(key, conv1d_spec(in_ch, out_ch, kernel, bias=bias))


def _pads_1d(padding: Any, length: int, kernel: int, stride: int, dilation: int) -> tuple[int, int]:
    """(lo, hi) zero padding of conv1d_apply's `padding` argument."""
    if padding is None:
        return kernel // 2, kernel // 2
    if isinstance(padding, str):
        mode = padding.upper()
        if mode == "VALID":
            return 0, 0
        if mode == "SAME":
            out = -(-length // stride)
            total = max((out - 1) * stride + dilation * (kernel - 1) + 1 - length, 0)
            return total // 2, total - total // 2
        raise ValueError(f"conv1d_apply: padding={padding!r} must be None, an int, a (lo, hi) "
                         f"pair, 'SAME' or 'VALID'")
    if isinstance(padding, int):
        return padding, padding
    lo, hi = padding
    return int(lo), int(hi)


def conv1d_apply(p: Params, x: Array, *, stride: int = 1, padding: Any = None,
                 dilation: int = 1) -> Array:
    """Cross-correlation like torch.nn.Conv1d, channels-last.

    x `[B, L, C_in]` -> `[B, L_out, C_out]`, L_out = floor((L + lo + hi - d(k-1) - 1) / s) + 1.
    padding: None (k // 2 on each side, the reference's `padding=kernel_size // 2`), an int
    (that many zeros each side), a (lo, hi) pair, or 'SAME' / 'VALID' (XLA semantics).

    Implemented as im2col (k shifted strided slices concatenated on the channel axis) and one
    matmul: XLA's CPU convolution falls onto a slow path when the sequence is not much longer
    than the kernel (a k=5 conv on length 4 ran ~90x slower than on length 16), which is exactly
    the U-Net's coarsest level.
    """
    if x.ndim != 3:
        raise ValueError(f"conv1d_apply: expected x [B, L, C], got shape {x.shape}")
    w = p["w"]
    k, cin, cout = w.shape
    _check_last_dim("conv1d_apply", x, cin)
    lo, hi = _pads_1d(padding, x.shape[1], k, stride, dilation)
    if min(lo, hi) < 0:
        raise ValueError(f"conv1d_apply: padding=({lo}, {hi}) must be >= 0")
    xp = jnp.pad(x, ((0, 0), (lo, hi), (0, 0))) if lo or hi else x
    span = dilation * (k - 1) + 1
    lout = (xp.shape[1] - span) // stride + 1
    if lout < 1:
        raise ValueError(f"conv1d_apply: input length {x.shape[1]} with padding ({lo}, {hi}) is "
                         f"shorter than the kernel span {span}")
    if k == 1 and stride == 1:
        cols = xp
    else:
        taps = [lax.slice_in_dim(xp, j * dilation, j * dilation + (lout - 1) * stride + 1,
                                 stride, axis=1) for j in range(k)]
        cols = taps[0] if k == 1 else jnp.concatenate(taps, axis=-1)  # [B, L_out, k*C_in]
    y = jnp.matmul(cols, w.reshape(k * cin, cout).astype(x.dtype))
    if "b" in p:
        y = y + p["b"].astype(y.dtype)
    return y


def conv_transpose1d_init(key: Array, in_ch: int, out_ch: int, kernel: int, *,
                          bias: bool = True) -> Params:
    """Transposed 1-D convolution (PyTorch nn.ConvTranspose1d init: fan_in = out_ch * kernel).

    Params: `w [k, in, out]` (y[n*s - p + j] += x[n] @ w[j]), optional `b [out]`.
    """
    return init_from_spec(key, conv_transpose1d_spec(in_ch, out_ch, kernel, bias=bias))


def conv_transpose1d_spec(in_ch: int, out_ch: int, kernel: int, *, bias: bool = True) -> dict:
    """ParamSpecs of `conv_transpose1d_init`."""
    _check_positive("conv_transpose1d_init", in_ch=in_ch, out_ch=out_ch, kernel=kernel)
    fan_in = out_ch * kernel
    p = {"w": torch_uniform_spec((kernel, in_ch, out_ch), fan_in)}
    if bias:
        p["b"] = torch_uniform_spec((out_ch,), fan_in)
    return p


def conv_transpose1d_apply(p: Params, x: Array, *, stride: int = 2, padding: int = 1,
                           output_padding: int = 0) -> Array:
    """Like torch.nn.ConvTranspose1d(k, stride, padding, output_padding), channels-last.

    x `[B, L, C_in]` -> `[B, (L - 1) * s - 2p + k + output_padding, C_out]`;
    y[b, n*s - p + j, o] = sum_i x[b, n, i] w[j, i, o] (+ b[o]).
    Implemented as one matmul x @ w (all taps) followed by an overlap-add of the taps.
    """
    if x.ndim != 3:
        raise ValueError(f"conv_transpose1d_apply: expected x [B, L, C], got shape {x.shape}")
    w = p["w"]
    k = w.shape[0]
    _check_last_dim("conv_transpose1d_apply", x, w.shape[1])
    lout = (x.shape[1] - 1) * stride - 2 * padding + k + output_padding
    if padding < 0 or lout < 1:
        raise ValueError(f"conv_transpose1d_apply: padding={padding} must be >= 0 and leave an "
                         f"output (length {lout} for input length {x.shape[1]})")
    if not 0 <= output_padding < stride:
        raise ValueError(f"conv_transpose1d_apply: output_padding={output_padding} must be in "
                         f"[0, stride={stride})")
    # Matmul + overlap-add instead of a conv with lhs_dilation: XLA's CPU backend runs dilated
    # convolutions on a slow generic path (10-30x slower than this at U-Net sizes).
    b, length, cin = x.shape
    cout = w.shape[2]
    q = -(-k // stride)  # taps per output phase
    wq = jnp.pad(w, ((0, q * stride - k), (0, 0), (0, 0))).astype(x.dtype)  # [q*s, in, out]
    z = jnp.matmul(x, jnp.moveaxis(wq, 0, 1).reshape(cin, q * stride * cout))
    z = z.reshape(b, length, q, stride, cout)  # z[:, n, i, r] lands at output (n + i) * s + r
    full = z[:, :, 0]
    if q > 1:
        full = jnp.pad(full, ((0, 0), (0, q - 1), (0, 0), (0, 0)))
        for i in range(1, q):
            full = full + jnp.pad(z[:, :, i], ((0, 0), (i, q - 1 - i), (0, 0), (0, 0)))
    full = full.reshape(b, (length + q - 1) * stride, cout)
    if padding + lout > full.shape[1]:
        full = jnp.pad(full, ((0, 0), (0, padding + lout - full.shape[1]), (0, 0)))
    y = full[:, padding:padding + lout]
    if "b" in p:
        y = y + p["b"].astype(y.dtype)
    return y


def conv2d_init(key: Array, in_ch: int, out_ch: int, kernel: int | tuple[int, int], *,
                bias: bool = True) -> Params:
    """2-D convolution (PyTorch nn.Conv2d init). Params: `w [kh, kw, in, out]`, optional `b`."""
    return init_from_spec(key, conv2d_spec(in_ch, out_ch, kernel, bias=bias))


def conv2d_spec(in_ch: int, out_ch: int, kernel: int | tuple[int, int], *,
                bias: bool = True) -> dict:
    """ParamSpecs of `conv2d_init`."""
    kh, kw_ = (kernel, kernel) if isinstance(kernel, int) else kernel
    _check_positive("conv2d_init", in_ch=in_ch, out_ch=out_ch, kh=kh, kw=kw_)
    fan_in = in_ch * kh * kw_
    p = {"w": torch_uniform_spec((kh, kw_, in_ch, out_ch), fan_in)}
    if bias:
        p["b"] = torch_uniform_spec((out_ch,), fan_in)
    return p


def conv2d_apply(p: Params, x: Array, *, stride: int | tuple[int, int] = 1,
                 padding: Any = "SAME") -> Array:
    """Cross-correlation like torch.nn.Conv2d, NHWC.

    x `[B, H, W, C_in]` -> `[B, H_out, W_out, C_out]`. padding: 'SAME' / 'VALID' (XLA
    semantics), an int p (p zeros on every side, PyTorch's `padding=p`), or
    ((top, bottom), (left, right)).
    """
    if x.ndim != 4:
        raise ValueError(f"conv2d_apply: expected x NHWC, got shape {x.shape}")
    w = p["w"]
    _check_last_dim("conv2d_apply", x, w.shape[2])
    strides = (stride, stride) if isinstance(stride, int) else tuple(stride)
    kh, kw = w.shape[:2]
    if isinstance(padding, str):
        pad: Any = padding.upper()
        if pad not in ("SAME", "VALID"):
            raise ValueError(f"conv2d_apply: padding={padding!r} must be 'SAME', 'VALID' or int")
    elif isinstance(padding, int):
        pad = [(padding, padding), (padding, padding)]
    else:
        pad = [tuple(int(v) for v in pr) for pr in padding]
    h, wd = x.shape[1:3]
    if (kh > 1 or kw > 1) and (h < 2 * kh or wd < 2 * kw or _im2col_on_cpu(h, wd)):
        # XLA's CPU convolution is ~50x slower on maps barely larger than the kernel (ResNet's
        # 2x2 layer4 maps at 64x64 input), and slower than im2col + matmul on small maps.
        y = _conv2d_im2col(x, w.astype(x.dtype), strides, pad)
    else:
        y = lax.conv_general_dilated(x, w.astype(x.dtype), strides, pad,
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    if "b" in p:
        y = y + p["b"].astype(y.dtype)
    return y


# On the CPU backend, maps of at most this many pixels go through im2col + one matmul: the
# `cpu` encoder's 14x14 and 7x7 layers, where it made a training step ~6 % faster than XLA's
# convolution (its weight gradient is a dilated convolution there; docs/policies.md). Larger
# maps (the 28x28 first layer, ResNet stages) and other backends keep the convolution.
IM2COL_MAX_PIXELS_CPU = 14 * 14


def _im2col_on_cpu(h: int, w: int) -> bool:
    return h * w <= IM2COL_MAX_PIXELS_CPU and jax.default_backend() == "cpu"


def _conv2d_im2col(x: Array, w: Array, strides: tuple[int, int], pad: Any) -> Array:
    kh, kw, cin, cout = w.shape
    if isinstance(pad, str):
        if pad == "VALID":
            pad = [(0, 0), (0, 0)]
        else:  # SAME
            pad = [_pads_1d("SAME", n, k, s, 1) for n, k, s in zip(x.shape[1:3], (kh, kw), strides)]
    (pt, pb), (pl, pr) = pad
    xp = jnp.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    ho = (xp.shape[1] - kh) // strides[0] + 1
    wo = (xp.shape[2] - kw) // strides[1] + 1
    if ho < 1 or wo < 1:
        raise ValueError(f"conv2d_apply: input {x.shape[1:3]} with padding {pad} is smaller "
                         f"than the kernel {(kh, kw)}")
    taps = [xp[:, i:i + (ho - 1) * strides[0] + 1:strides[0], j:j + (wo - 1) * strides[1] + 1:strides[1]]
            for i in range(kh) for j in range(kw)]
    return jnp.matmul(jnp.concatenate(taps, axis=-1), w.reshape(kh * kw * cin, cout))


def max_pool2d(x: Array, *, window: int = 3, stride: int = 2, padding: int = 1) -> Array:
    """Max pooling like torch.nn.MaxPool2d(window, stride, padding) for NHWC x (pads with -inf)."""
    if x.ndim != 4:
        raise ValueError(f"max_pool2d: expected x NHWC, got shape {x.shape}")
    # a Python -inf init with lax.max is what JAX recognises as the differentiable max monoid
    return lax.reduce_window(x, -jnp.inf, lax.max, (1, window, window, 1), (1, stride, stride, 1),
                             [(0, 0), (padding, padding), (padding, padding), (0, 0)])


# ----------------------------------------------------------------------------------------------
# Normalisation and activations
# ----------------------------------------------------------------------------------------------


def group_norm_spec(channels: int) -> dict:
    """ParamSpecs of `group_norm_init`."""
    _check_positive("group_norm_init", channels=channels)
    return {"scale": ParamSpec("const", (channels,), 1.0), "bias": ParamSpec("const", (channels,), 0.0)}


def group_norm_init(channels: int) -> Params:
    """GroupNorm affine parameters (PyTorch init): `scale [C]` = 1, `bias [C]` = 0."""
    _check_positive("group_norm_init", channels=channels)
    return {"scale": jnp.ones((channels,), jnp.float32), "bias": jnp.zeros((channels,), jnp.float32)}


def group_norm_apply(p: Params, x: Array, *, groups: int, eps: float = 1e-5,
                     batch_dims: int = 1) -> Array:
    """torch.nn.GroupNorm(groups, C) for channels-last x `[*batch, *spatial, C]`.

    The first `batch_dims` axes are independent examples; statistics (mean and biased
    variance) are taken per example and group over all remaining axes and the C // groups
    channels of the group. Statistics are computed in float32 (float64 for float64 x); the
    output has x's dtype.
    """
    c = x.shape[-1]
    _check_last_dim("group_norm_apply", x, p["scale"].shape[0])
    if groups <= 0 or c % groups:
        raise ValueError(f"group_norm_apply: groups={groups} must divide the {c} channels")
    if x.ndim < batch_dims + 1:
        raise ValueError(f"group_norm_apply: x shape {x.shape} has no channel axis after "
                         f"{batch_dims} batch axes")
    stat = jnp.promote_types(x.dtype, jnp.float32)  # float32 for bf16/f16/f32, float64 for f64
    xf = x.astype(stat)
    xg = xf.reshape(x.shape[:-1] + (groups, c // groups))
    axes = tuple(range(batch_dims, xg.ndim - 2)) + (xg.ndim - 1,)
    mean = jnp.mean(xg, axis=axes, keepdims=True)
    var = jnp.mean(jnp.square(xg - mean), axis=axes, keepdims=True)
    y = ((xg - mean) * lax.rsqrt(var + eps)).reshape(x.shape)
    y = y * p["scale"].astype(stat) + p["bias"].astype(stat)
    return y.astype(x.dtype)


# Mish's closed forms in one exponential: with e = exp(x) and n = e (e + 2),
# tanh(softplus(x)) = ((1 + e)^2 - 1) / ((1 + e)^2 + 1) = n / (n + 2), and
# d/dx mish = n / (n + 2) + 4 x e (1 + e) / (n + 2)^2. Past x = 20 tanh(softplus(x)) is 1 in
# float32 (and n would overflow past ~44), so x is capped there. On the CPU this makes a `cpu`
# training step ~4-6 % faster than exp + log1p + tanh and their autodiff (docs/policies.md,
# "Training speed").
_MISH_CAP = 20.0


def _mish_terms(x: Array) -> tuple[Array, Array, Array]:
    """(e, n + 2, tanh(softplus(x)) = n / (n + 2)) of the closed forms above."""
    e = jnp.exp(jnp.minimum(x, _MISH_CAP))
    n = e * (e + 2)
    d = n + 2
    return e, d, n / d


@jax.custom_jvp
def mish(x: Array) -> Array:
    """Mish: x * tanh(softplus(x)) (computed as x * n / (n + 2), n = e^x (e^x + 2))."""
    return x * _mish_terms(x)[2]


@mish.defjvp
def _mish_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    e, d, th = _mish_terms(x)
    slope = jnp.where(x > _MISH_CAP, jnp.ones_like(x), th + 4 * x * e * (1 + e) / (d * d))
    return x * th, slope * t


def relu(x: Array) -> Array:
    """ReLU: max(x, 0)."""
    return jnp.maximum(x, 0)


# ----------------------------------------------------------------------------------------------
# Embeddings and pooling
# ----------------------------------------------------------------------------------------------


def sinusoidal_embedding(t: Array, dim: int, *, max_period: float = 10000.0) -> Array:
    """The reference's SinusoidalPosEmb: t `[B]` (int or float) -> float32 `[B, dim]`.

    half = dim // 2, f_i = exp(-i * ln(max_period) / (half - 1)), out = [sin(t f), cos(t f)].
    A scalar t is treated as `[1]`. dim must be even and >= 4.
    """
    if dim < 4 or dim % 2:
        raise ValueError(f"sinusoidal_embedding: dim={dim} must be even and >= 4")
    t = jnp.atleast_1d(jnp.asarray(t)).astype(jnp.float32)
    if t.ndim != 1:
        raise ValueError(f"sinusoidal_embedding: expected t [B], got shape {t.shape}")
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * (-math.log(max_period) / (half - 1)))
    arg = t[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def spatial_softmax_init(key: Array, in_ch: int, num_kp: int) -> Params:
    """Spatial soft-argmax (robomimic's SpatialSoftmax with num_kp set): a 1x1 conv
    in_ch -> num_kp keypoint maps (PyTorch Conv2d init). Params: {'conv': conv2d params}."""
    return init_from_spec(key, spatial_softmax_spec(in_ch, num_kp))


def spatial_softmax_spec(in_ch: int, num_kp: int) -> dict:
    """ParamSpecs of `spatial_softmax_init`."""
    return {"conv": conv2d_spec(in_ch, num_kp, 1)}


def spatial_softmax_apply(p: Params, x: Array, *, temperature: float = 1.0) -> Array:
    """Expected image coordinates of each keypoint map.

    x NHWC `[B, H, W, C]` -> `[B, 2 * num_kp]`, laid out (x_0, y_0, x_1, y_1, ...) like
    robomimic. The maps are softmaxed over the H*W positions (logits / temperature) and the
    coordinates are x = linspace(-1, 1, W) along width, y = linspace(-1, 1, H) along height.
    The softmax is computed in float32 (float64 for float64 x); output has x's dtype.
    """
    feat = conv2d_apply(p["conv"], x, padding="VALID")
    b, h, w, k = feat.shape
    stat = jnp.promote_types(feat.dtype, jnp.float32)
    logits = feat.astype(stat).reshape(b, h * w, k) / temperature
    att = jax.nn.softmax(logits, axis=1)  # [B, HW, K]
    ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h, dtype=stat),
                          jnp.linspace(-1.0, 1.0, w, dtype=stat), indexing="ij")
    pos = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)  # [HW, 2]
    kp = jnp.einsum("bpk,pd->bkd", att, pos)  # [B, K, 2]
    return kp.reshape(b, 2 * k).astype(x.dtype)
