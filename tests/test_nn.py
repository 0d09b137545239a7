"""Layers, encoders and the conditional 1-D U-Net against float64 numpy references."""

from __future__ import annotations

import functools
import math


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfgdp_jax.nn import encoders as enc
from cfgdp_jax.nn import layers as L
from cfgdp_jax.nn import unet1d as U

RNG = np.random.default_rng(0)


def _np(p):
    return jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), p)


# ----------------------------------------------------------------------------------------------
# float64 numpy references (written from the PyTorch definitions, channels-last)
# ----------------------------------------------------------------------------------------------


def ref_conv1d(x, w, b, stride, pad_lo, pad_hi):
    bsz, length, cin = x.shape
    k, _, cout = w.shape
    xp = np.zeros((bsz, length + pad_lo + pad_hi, cin))
    xp[:, pad_lo:pad_lo + length] = x
    lout = (xp.shape[1] - k) // stride + 1
    y = np.zeros((bsz, lout, cout))
    for t in range(lout):
        for j in range(k):
            y[:, t] += xp[:, t * stride + j] @ w[j]
    return y + (0 if b is None else b)


def ref_conv_transpose1d(x, w, b, stride, padding, output_padding=0):
    bsz, length, _ = x.shape
    k, _, cout = w.shape
    full = np.zeros((bsz, (length - 1) * stride + k + output_padding, cout))
    for n in range(length):
        for j in range(k):
            full[:, n * stride + j] += x[:, n] @ w[j]
    lout = (length - 1) * stride - 2 * padding + k + output_padding
    return full[:, padding:padding + lout] + b


def ref_conv2d(x, w, b, stride, pads):
    (pt, pb), (pl, pr) = pads
    bsz, h, wd, cin = x.shape
    kh, kw, _, cout = w.shape
    xp = np.zeros((bsz, h + pt + pb, wd + pl + pr, cin))
    xp[:, pt:pt + h, pl:pl + wd] = x
    ho = (xp.shape[1] - kh) // stride + 1
    wo = (xp.shape[2] - kw) // stride + 1
    y = np.zeros((bsz, ho, wo, cout))
    for i in range(ho):
        for j in range(wo):
            patch = xp[:, i * stride:i * stride + kh, j * stride:j * stride + kw]
            y[:, i, j] = np.einsum("bhwc,hwco->bo", patch, w)
    return y + b


def same_pads(n, k, s):
    out = -(-n // s)
    total = max((out - 1) * s + k - n, 0)
    return total // 2, total - total // 2


def ref_group_norm(x, scale, bias, groups, eps=1e-5):
    # torch layout: [N, C, *] -> [N, G, -1]
    xc = np.moveaxis(x, -1, 1)
    n, c = xc.shape[:2]
    g = xc.reshape(n, groups, -1)
    mean = g.mean(-1, keepdims=True)
    var = g.var(-1, keepdims=True)
    y = ((g - mean) / np.sqrt(var + eps)).reshape(xc.shape)
    shape = (1, c) + (1,) * (xc.ndim - 2)
    y = y * scale.reshape(shape) + bias.reshape(shape)
    return np.moveaxis(y, 1, -1)


def ref_mish(x):
    return x * np.tanh(np.log1p(np.exp(x)))


def ref_spatial_softmax(x, w, b):
    feat = np.einsum("bhwc,ck->bhwk", x, w[0, 0]) + b
    bsz, h, wd, k = feat.shape
    out = np.zeros((bsz, k, 2))
    xs = np.linspace(-1, 1, wd)
    ys = np.linspace(-1, 1, h)
    for bi in range(bsz):
        for ki in range(k):
            m = feat[bi, :, :, ki]
            e = np.exp(m - m.max())
            a = e / e.sum()
            out[bi, ki, 0] = (a.sum(0) * xs).sum()
            out[bi, ki, 1] = (a.sum(1) * ys).sum()
    return out.reshape(bsz, 2 * k)


def ref_res_block(p, x, cond, groups):
    def block(bp, h):
        w, bb = bp["conv"]["w"], bp["conv"]["b"]
        k = w.shape[0]
        h = ref_conv1d(h, w, bb, 1, k // 2, k // 2)
        return ref_mish(ref_group_norm(h, bp["norm"]["scale"], bp["norm"]["bias"], groups))

    out = block(p["block0"], x)
    c = out.shape[-1]
    e = ref_mish(cond) @ p["film"]["w"] + p["film"]["b"]
    out = e[:, None, :c] * out + e[:, None, c:]
    out = block(p["block1"], out)
    res = x if "residual" not in p else ref_conv1d(x, p["residual"]["w"], p["residual"]["b"], 1, 0, 0)
    return out + res


# ----------------------------------------------------------------------------------------------
# Layers vs numpy
# ----------------------------------------------------------------------------------------------


def _close(a, b, tol=2e-5):
    a = np.asarray(a, np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    err = np.max(np.abs(a - b)) / max(1.0, np.max(np.abs(b)))
    assert err < tol, err


def test_dense_matches_numpy():
    p = L.dense_init(jax.random.PRNGKey(0), 5, 3)
    x = RNG.normal(size=(2, 4, 5)).astype(np.float32)
    _close(L.dense_apply(p, x), x.astype(np.float64) @ _np(p)["w"] + _np(p)["b"])
    with pytest.raises(ValueError, match="dense_apply"):
        L.dense_apply(p, x[..., :4])


@pytest.mark.parametrize("kernel,stride,padding,length", [
    (5, 1, None, 9), (3, 2, 1, 9), (4, 1, (1, 2), 9), (3, 1, 0, 9), (1, 1, None, 6), (1, 2, 0, 7),
    (5, 1, None, 4), (5, 1, None, 2), (3, 2, "SAME", 9), (4, 3, "SAME", 8), (3, 1, "VALID", 5)])
def test_conv1d_matches_numpy(kernel, stride, padding, length):
    p = L.conv1d_init(jax.random.PRNGKey(1), 3, 4, kernel)
    x = RNG.normal(size=(2, length, 3)).astype(np.float32)
    if padding is None:
        lo = hi = kernel // 2
    elif padding == "SAME":
        lo, hi = same_pads(length, kernel, stride)
    elif padding == "VALID":
        lo = hi = 0
    elif isinstance(padding, int):
        lo = hi = padding
    else:
        lo, hi = padding
    y = L.conv1d_apply(p, x, stride=stride, padding=padding)
    _close(y, ref_conv1d(x.astype(np.float64), _np(p)["w"], _np(p)["b"], stride, lo, hi))
    if padding == "SAME" or (padding is None and kernel % 2):
        assert y.shape[1] == -(-length // stride)


def test_conv1d_dilation_matches_numpy():
    p = L.conv1d_init(jax.random.PRNGKey(1), 2, 3, 3)
    x = RNG.normal(size=(1, 10, 2))
    y = L.conv1d_apply(p, jnp.asarray(x, jnp.float32), padding=2, dilation=2)
    w = np.zeros((5, 2, 3))
    w[::2] = _np(p)["w"]  # a dilated kernel is a sparse wider kernel
    _close(y, ref_conv1d(x, w, _np(p)["b"], 1, 2, 2))
    with pytest.raises(ValueError, match="kernel span"):
        L.conv1d_apply(p, jnp.zeros((1, 1, 2)), padding=0)


@pytest.mark.parametrize("kernel,stride,padding,outpad", [(4, 2, 1, 0), (3, 2, 0, 1), (5, 3, 2, 0), (3, 1, 1, 0), (4, 2, 0, 1), (2, 2, 3, 0)])
def test_conv_transpose1d_matches_numpy_and_torch_length(kernel, stride, padding, outpad):
    p = L.conv_transpose1d_init(jax.random.PRNGKey(2), 3, 2, kernel)
    x = RNG.normal(size=(2, 5, 3)).astype(np.float32)
    y = L.conv_transpose1d_apply(p, x, stride=stride, padding=padding, output_padding=outpad)
    assert y.shape[1] == (5 - 1) * stride - 2 * padding + kernel + outpad  # torch's formula
    _close(y, ref_conv_transpose1d(x.astype(np.float64), _np(p)["w"], _np(p)["b"], stride,
                                   padding, outpad))


def test_upsample_doubles_and_downsample_halves_length():
    up = L.conv_transpose1d_init(jax.random.PRNGKey(0), 4, 4, 4)
    down = L.conv1d_init(jax.random.PRNGKey(1), 4, 4, 3)
    x = jnp.ones((1, 8, 4))
    assert L.conv_transpose1d_apply(up, x, stride=2, padding=1).shape == (1, 16, 4)
    assert L.conv1d_apply(down, x, stride=2, padding=1).shape == (1, 4, 4)


@pytest.mark.parametrize("kernel,stride,padding,hw", [
    # maps of more than IM2COL_MAX_PIXELS_CPU pixels: XLA's convolution
    (3, 1, "SAME", (17, 16)), (3, 2, "SAME", (17, 16)), (4, 2, "SAME", (17, 16)), (7, 2, 3, (17, 16)),
    (3, 2, 1, (17, 16)), (1, 2, 0, (17, 16)), (3, 1, "VALID", (17, 16)),
    # small maps take the im2col path (on the CPU: up to 14x14 pixels, the cpu encoder's layers)
    (3, 2, 1, (14, 14)), (3, 2, 1, (7, 7)), (3, 1, "SAME", (9, 8)), (1, 1, "VALID", (4, 4)),
    (3, 1, 1, (2, 2)), (3, 2, 1, (4, 5)), (3, 1, "SAME", (3, 2)), (4, 2, "SAME", (5, 3)), (3, 1, "VALID", (3, 4))])
def test_conv2d_matches_numpy(kernel, stride, padding, hw):
    p = L.conv2d_init(jax.random.PRNGKey(3), 2, 3, kernel)
    x = RNG.normal(size=(2, *hw, 2)).astype(np.float32)
    if padding == "SAME":
        pads = (same_pads(hw[0], kernel, stride), same_pads(hw[1], kernel, stride))
    elif padding == "VALID":
        pads = ((0, 0), (0, 0))
    else:
        pads = ((padding, padding), (padding, padding))
    y = L.conv2d_apply(p, x, stride=stride, padding=padding)
    _close(y, ref_conv2d(x.astype(np.float64), _np(p)["w"], _np(p)["b"], stride, pads))


def test_max_pool2d_matches_numpy():
    x = RNG.normal(size=(1, 7, 6, 2)).astype(np.float32)
    y = np.asarray(L.max_pool2d(jnp.asarray(x), window=3, stride=2, padding=1))
    xp = np.full((1, 9, 8, 2), -np.inf)
    xp[:, 1:8, 1:7] = x
    ref = np.stack([np.stack([xp[:, 2 * i:2 * i + 3, 2 * j:2 * j + 3].max((1, 2))
                              for j in range(3)], 1) for i in range(4)], 1)
    np.testing.assert_array_equal(y, ref)


@pytest.mark.parametrize("shape,groups", [((3, 10, 8), 2), ((2, 5, 4, 6), 3), ((2, 6), 3), ((2, 16, 16), 8)])
def test_group_norm_matches_numpy(shape, groups):
    c = shape[-1]
    p = {"scale": jnp.asarray(RNG.normal(size=c), jnp.float32),
         "bias": jnp.asarray(RNG.normal(size=c), jnp.float32)}
    x = (3.0 + 2.0 * RNG.normal(size=shape)).astype(np.float32)
    y = L.group_norm_apply(p, x, groups=groups)
    _close(y, ref_group_norm(x.astype(np.float64), _np(p)["scale"], _np(p)["bias"], groups), 1e-4)
    with pytest.raises(ValueError, match="groups"):
        L.group_norm_apply(p, x, groups=c + 1)


def test_group_norm_bfloat16_keeps_float32_statistics():
    # Large offset: bf16 statistics would lose the signal entirely (bf16 has 8 mantissa bits).
    x = (1000.0 + RNG.normal(size=(2, 16, 8))).astype(np.float32)
    p = L.group_norm_init(8)
    y = L.group_norm_apply(p, jnp.asarray(x), groups=4)
    yb = L.group_norm_apply(p, jnp.asarray(x).astype(jnp.bfloat16), groups=4)
    assert yb.dtype == jnp.bfloat16
    xb = np.asarray(jnp.asarray(x).astype(jnp.bfloat16).astype(jnp.float32), np.float64)
    ref = ref_group_norm(xb, np.ones(8), np.zeros(8), 4)
    assert np.max(np.abs(np.asarray(yb, np.float64) - ref)) < 0.05
    assert np.std(np.asarray(y)) > 0.9


def test_mish_relu():
    x = np.linspace(-6, 6, 101)
    _close(L.mish(jnp.asarray(x, jnp.float32)), ref_mish(x), 1e-5)
    # value and slope over the whole float32 range, against float64 closed forms: no overflow
    # past the cap, x for large x, ~x e^x for very negative x
    x = np.concatenate([np.linspace(-120, 120, 4801), [-1e30, -88.0, 19.99, 20.0, 20.01, 44.5, 1e30]])
    xf = jnp.asarray(x, jnp.float32)
    x64 = np.asarray(xf, np.float64)
    sp = np.logaddexp(0.0, x64)
    sig = np.exp(-np.logaddexp(0.0, -x64))
    ref_slope = np.tanh(sp) + x64 * sig * (1.0 - np.tanh(sp) ** 2)
    ref_val = x64 * np.tanh(sp)
    val, slope = jax.vmap(jax.value_and_grad(L.mish))(xf)
    assert np.all(np.isfinite(np.asarray(val))) and np.all(np.isfinite(np.asarray(slope)))
    np.testing.assert_allclose(np.asarray(val, np.float64), ref_val, rtol=2e-6, atol=1e-30)
    np.testing.assert_allclose(np.asarray(slope, np.float64), ref_slope, rtol=1e-5, atol=1e-6)
    xf = x.astype(np.float32)
    np.testing.assert_array_equal(np.asarray(L.relu(jnp.asarray(xf))), np.maximum(xf, 0))


def test_sinusoidal_embedding_matches_reference_formula():
    t = np.array([0.0, 1.0, 7.0, 99.0])
    dim = 16
    half = dim // 2
    f = np.exp(-np.arange(half) * math.log(10000.0) / (half - 1))
    ref = np.concatenate([np.sin(t[:, None] * f), np.cos(t[:, None] * f)], -1)
    y = L.sinusoidal_embedding(jnp.asarray(t.astype(np.int32)), dim)
    assert y.shape == (4, 16) and y.dtype == jnp.float32
    _close(y, ref, 1e-5)
    np.testing.assert_allclose(np.asarray(y[0]), np.r_[np.zeros(half), np.ones(half)])
    assert L.sinusoidal_embedding(3, dim).shape == (1, dim)


def test_spatial_softmax_matches_numpy_and_locates_peaks():
    p = L.spatial_softmax_init(jax.random.PRNGKey(4), 3, 5)
    x = RNG.normal(size=(2, 6, 7, 3)).astype(np.float32)
    y = L.spatial_softmax_apply(p, x)
    assert y.shape == (2, 10)
    _close(y, ref_spatial_softmax(x.astype(np.float64), _np(p)["conv"]["w"], _np(p)["conv"]["b"]))
    # a sharp peak at row 1, column 5 of a 5x6 map -> (x, y) = (linspace(-1,1,6)[5], linspace(-1,1,5)[1])
    pk = {"conv": {"w": jnp.ones((1, 1, 1, 1)), "b": jnp.zeros((1,))}}
    img = np.zeros((1, 5, 6, 1), np.float32)
    img[0, 1, 5, 0] = 50.0
    np.testing.assert_allclose(np.asarray(L.spatial_softmax_apply(pk, img)), [[1.0, -0.5]], atol=1e-5)


def test_init_scales_match_pytorch_defaults():
    p = L.dense_init(jax.random.PRNGKey(5), 400, 300)
    bound = 1 / math.sqrt(400)
    w = np.asarray(p["w"])
    assert np.abs(w).max() <= bound and abs(w.std() - bound / math.sqrt(3)) < 0.02 * bound
    assert np.abs(np.asarray(p["b"])).max() <= bound
    c = L.conv1d_init(jax.random.PRNGKey(6), 64, 32, 5)
    assert abs(np.asarray(c["w"]).std() * math.sqrt(3 * 64 * 5) - 1) < 0.05
    t = L.conv_transpose1d_init(jax.random.PRNGKey(7), 16, 64, 4)  # torch fan_in = out * k
    assert abs(np.asarray(t["w"]).std() * math.sqrt(3 * 64 * 4) - 1) < 0.05
    g = L.group_norm_init(6)
    assert np.all(np.asarray(g["scale"]) == 1) and np.all(np.asarray(g["bias"]) == 0)
    assert "b" not in L.dense_init(jax.random.PRNGKey(0), 2, 2, bias=False)
    # one flat draw per model: eager, jit and eval_shape agree
    eager = L.conv1d_init(jax.random.PRNGKey(9), 3, 4, 5)
    jitted = jax.jit(lambda k: L.conv1d_init(k, 3, 4, 5))(jax.random.PRNGKey(9))
    for a, b in zip(jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(jitted)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    other = L.conv1d_init(jax.random.PRNGKey(10), 3, 4, 5)
    assert not np.allclose(np.asarray(eager["w"]), np.asarray(other["w"]))
    assert not np.allclose(np.asarray(eager["w"]).ravel()[:4], np.asarray(eager["b"]))


def test_count_params_counts_shapes():
    tree = {"a": jnp.zeros((3, 4)), "b": [jnp.zeros(5), {"c": jax.ShapeDtypeStruct((2, 2), jnp.float32)}]}
    assert L.count_params(tree) == 12 + 5 + 4


# ----------------------------------------------------------------------------------------------
# Finite-difference gradient checks (float64)
# ----------------------------------------------------------------------------------------------


def _fd_check(fn, params, x, n_dirs=3, eps=1e-6):
    """Directional derivatives of sum(fn(params, x) * r) against central differences."""
    with jax.enable_x64(True):
        params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), params)
        x = jnp.asarray(x, jnp.float64)
        r = jnp.asarray(RNG.normal(size=fn(params, x).shape))
        loss = jax.jit(lambda p, x: jnp.sum(fn(p, x) * r))
        gp, gx = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, x)
        leaves, tdef = jax.tree_util.tree_flatten(params)
        for _ in range(n_dirs):
            dp = jax.tree_util.tree_unflatten(tdef, [jnp.asarray(RNG.normal(size=l.shape)) for l in leaves])
            dx = jnp.asarray(RNG.normal(size=x.shape))
            plus = loss(jax.tree_util.tree_map(lambda a, d: a + eps * d, params, dp), x + eps * dx)
            minus = loss(jax.tree_util.tree_map(lambda a, d: a - eps * d, params, dp), x - eps * dx)
            fd = float((plus - minus) / (2 * eps))
            an = float(sum(jnp.vdot(g, d) for g, d in zip(jax.tree_util.tree_leaves(gp),
                                                           jax.tree_util.tree_leaves(dp)))
                       + jnp.vdot(gx, dx))
            assert abs(fd - an) <= 1e-6 * max(1.0, abs(an)), (fd, an)


def test_gradcheck_dense():
    _fd_check(L.dense_apply, L.dense_init(jax.random.PRNGKey(0), 4, 3), RNG.normal(size=(2, 4)))


def test_gradcheck_conv1d():
    _fd_check(lambda p, x: L.conv1d_apply(p, x, stride=2, padding=1),
              L.conv1d_init(jax.random.PRNGKey(1), 3, 2, 3), RNG.normal(size=(2, 7, 3)))


def test_gradcheck_conv_transpose1d():
    _fd_check(lambda p, x: L.conv_transpose1d_apply(p, x),
              L.conv_transpose1d_init(jax.random.PRNGKey(1), 3, 2, 4), RNG.normal(size=(2, 4, 3)))


@pytest.mark.parametrize("hw", [(15, 14), (7, 8), (3, 2)])  # lax conv and im2col paths
def test_gradcheck_conv2d(hw):
    _fd_check(lambda p, x: L.conv2d_apply(p, x, stride=2, padding=1),
              L.conv2d_init(jax.random.PRNGKey(2), 2, 3, 3), RNG.normal(size=(1, *hw, 2)))


def test_gradcheck_mish():
    x = np.concatenate([RNG.normal(size=20) * 4, [-30.0, -5.0, 0.0, 19.5, 20.5, 30.0]])
    _fd_check(lambda p, x: L.mish(x * p["s"]), {"s": jnp.ones(())}, x)


def test_gradcheck_max_pool2d():
    _fd_check(lambda p, x: L.max_pool2d(x * p["s"]), {"s": jnp.ones(())}, RNG.normal(size=(1, 5, 6, 2)))


def test_gradcheck_group_norm():
    p = {"scale": jnp.asarray(RNG.normal(size=6)), "bias": jnp.asarray(RNG.normal(size=6))}
    _fd_check(lambda p, x: L.group_norm_apply(p, x, groups=3), p, RNG.normal(size=(2, 5, 6)))


def test_gradcheck_spatial_softmax():
    _fd_check(L.spatial_softmax_apply, L.spatial_softmax_init(jax.random.PRNGKey(3), 2, 3),
              RNG.normal(size=(1, 4, 5, 2)))


def test_residual_block_matches_numpy_and_gradcheck():
    p = U.cond_res_block_init(jax.random.PRNGKey(8), 4, 8, 6, kernel=3)
    assert "residual" in p and p["film"]["w"].shape == (6, 16)
    x = RNG.normal(size=(2, 8, 4))
    cond = RNG.normal(size=(2, 6))
    y = U.cond_res_block_apply(p, jnp.asarray(x, jnp.float32), jnp.asarray(cond, jnp.float32), n_groups=4)
    _close(y, ref_res_block(_np(p), x, cond, 4), 1e-4)
    c = jnp.asarray(cond)
    _fd_check(lambda p, x: U.cond_res_block_apply(p, x, c.astype(x.dtype), n_groups=4), p, x)
    same = U.cond_res_block_init(jax.random.PRNGKey(8), 8, 8, 6, kernel=3)
    assert "residual" not in same


# ----------------------------------------------------------------------------------------------
# U-Net
# ----------------------------------------------------------------------------------------------

PAPER_UNET = dict(down_dims=(512, 1024, 2048), kernel_size=5, n_groups=8, step_embed_dim=128,
                  cond_predict_scale=True)


@pytest.mark.parametrize("input_dim,cond_dim,expected", [(2, 132, 251_511_938), (7, 2066, 306_981_511)])
def test_paper_unet_parameter_count_matches_reference(input_dim, cond_dim, expected):
    shapes = jax.eval_shape(functools.partial(U.unet1d_init, input_dim=input_dim,
                                              global_cond_dim=cond_dim, **PAPER_UNET),
                            jax.random.PRNGKey(0))
    n = L.count_params(shapes)
    print(f"paper U-Net input_dim={input_dim} global_cond_dim={cond_dim}: {n:,} parameters")
    assert n == expected


TINY = dict(down_dims=(16, 32, 64), kernel_size=5, n_groups=8, step_embed_dim=16)


@pytest.fixture(scope="module")
def tiny_unet():
    params = U.unet1d_init(jax.random.PRNGKey(0), 7, 10, **TINY)
    fn = jax.jit(U.unet1d_apply)
    return params, fn


def test_unet_shapes_and_structure(tiny_unet):
    params, fn = tiny_unet
    assert sorted(params) == ["down_0", "down_1", "down_2", "final", "mid_0", "mid_1", "step", "up_0", "up_1"]
    assert "down" not in params["down_2"] and "down" in params["down_1"]
    assert params["up_0"]["res0"]["block0"]["conv"]["w"].shape == (5, 128, 32)
    assert params["down_0"]["res0"]["film"]["w"].shape == (16 + 10, 32)
    x = jnp.asarray(RNG.normal(size=(3, 16, 7)), jnp.float32)
    y = fn(params, x, jnp.array([0, 5, 99]), jnp.zeros((3, 10)))
    assert y.shape == (3, 16, 7) and y.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(y)))
    with pytest.raises(ValueError, match="horizon"):
        U.unet1d_apply(params, x[:, :10], jnp.zeros(3), jnp.zeros((3, 10)))
    with pytest.raises(ValueError, match="global_cond"):
        U.unet1d_apply(params, x, jnp.zeros(3), jnp.zeros((3, 9)))


def test_unet_output_depends_on_cond_and_step_per_example(tiny_unet):
    params, fn = tiny_unet
    x = jnp.asarray(np.repeat(RNG.normal(size=(1, 16, 7)), 4, 0), jnp.float32)
    g = np.repeat(RNG.normal(size=(1, 10)), 4, 0)
    g[1] += 1.0  # example 1: other condition
    k = jnp.array([10, 10, 60, 10])  # example 2: other step
    y = np.asarray(fn(params, x, k, jnp.asarray(g, jnp.float32)))
    base = np.abs(y[0]).mean()
    assert np.abs(y[1] - y[0]).mean() > 1e-2 * base  # depends on global_cond
    assert np.abs(y[2] - y[0]).mean() > 1e-2 * base  # depends on k
    np.testing.assert_allclose(y[3], y[0], rtol=1e-5, atol=1e-6)  # same inputs, same output
    # scalar k broadcasts; float k works like the int
    y_scalar = np.asarray(fn(params, x, 10, jnp.asarray(g, jnp.float32)))
    np.testing.assert_allclose(y_scalar[0], y[0], rtol=1e-5, atol=1e-6)


def test_unet_vmap_and_bfloat16(tiny_unet):
    params, fn = tiny_unet
    x = jnp.asarray(RNG.normal(size=(2, 3, 16, 7)), jnp.float32)
    k = jnp.array([[1, 2, 3], [4, 5, 6]])
    g = jnp.asarray(RNG.normal(size=(2, 3, 10)), jnp.float32)
    yv = jax.vmap(fn, in_axes=(None, 0, 0, 0))(params, x, k, g)
    y0 = fn(params, x[0], k[0], g[0])
    np.testing.assert_allclose(np.asarray(yv[0]), np.asarray(y0), rtol=1e-4, atol=1e-5)
    pb = jax.tree_util.tree_map(lambda a: a.astype(jnp.bfloat16), params)
    yb = fn(pb, x[0].astype(jnp.bfloat16), k[0], g[0].astype(jnp.bfloat16))
    assert yb.dtype == jnp.bfloat16
    rel = float(jnp.linalg.norm(yb.astype(jnp.float32) - y0) / jnp.linalg.norm(y0))
    assert rel < 0.1, rel


def test_unet_cond_cache_equals_the_uncached_call(tiny_unet):
    # the sampler's cache of the global condition's FiLM share: same function of (x, k, gc)
    params, fn = tiny_unet
    x = jnp.asarray(RNG.normal(size=(3, 16, 7)), jnp.float32)
    g = jnp.asarray(RNG.normal(size=(3, 10)), jnp.float32)
    k = jnp.array([0, 37, 99])
    cache = jax.jit(U.unet1d_cond_cache)(params, g)
    assert len(cache["blocks"]) == 3 * 2 + 2 + 2 * 2 and cache["blocks"][0].shape == (3, 2 * 16)
    y = np.asarray(fn(params, x, k, g))
    apply_cached = jax.jit(lambda p, x, k, c: U.unet1d_apply(p, x, k, None, cond_cache=c))
    yc = np.asarray(apply_cached(params, x, k, cache))
    np.testing.assert_allclose(yc, y, rtol=1e-5, atol=1e-5)
    # and it is the cache that carries the condition: another gc's cache changes the output
    other = jax.jit(U.unet1d_cond_cache)(params, g + 1.0)
    yo = np.asarray(apply_cached(params, x, k, other))
    assert np.abs(yo - y).mean() > 1e-2 * np.abs(y).mean()
    with pytest.raises(ValueError, match="not both"):
        U.unet1d_apply(params, x, k, g, cond_cache=cache)
    with pytest.raises(ValueError, match="global_cond"):
        U.unet1d_cond_cache(params, g[:, :9])


def test_unet_gradients_reach_every_parameter():
    # two levels (one down-, one upsample) keep the compile short; same code paths as three
    params = U.unet1d_init(jax.random.PRNGKey(1), 7, 10, down_dims=(16, 32), kernel_size=3,
                           n_groups=8, step_embed_dim=16)
    x = jnp.asarray(RNG.normal(size=(2, 16, 7)), jnp.float32)
    g = jnp.asarray(RNG.normal(size=(2, 10)), jnp.float32)
    grads = jax.jit(jax.grad(lambda p: jnp.mean(U.unet1d_apply(p, x, jnp.array([3, 40]), g) ** 2)))(params)
    for path, leaf in jax.tree_util.tree_leaves_with_path(grads):
        assert np.all(np.isfinite(np.asarray(leaf))), path
        assert float(jnp.max(jnp.abs(leaf))) > 0, jax.tree_util.keystr(path)


# ----------------------------------------------------------------------------------------------
# Encoders
# ----------------------------------------------------------------------------------------------


def test_resnet18_gn_parameter_count_matches_torchvision():
    # torchvision resnet18: 11,689,512 parameters; fc (512*1000 + 1000) removed -> 11,176,512.
    # GroupNorm has the same per-channel affine parameters as BatchNorm (no running stats).
    n = L.count_params(jax.eval_shape(enc.resnet18_gn_init, jax.random.PRNGKey(0)))
    print(f"resnet18_gn (avgpool): {n:,} parameters")
    assert n == 11_689_512 - 513_000 == 11_176_512
    n_ss = L.count_params(jax.eval_shape(functools.partial(enc.resnet18_gn_init, feature="spatial_softmax",
                                                           num_kp=32), jax.random.PRNGKey(0)))
    assert n_ss == 11_176_512 + 512 * 32 + 32


def test_resnet18_gn_forward_shapes():
    p = enc.resnet18_gn_init(jax.random.PRNGKey(0), feature="spatial_softmax", num_kp=4)
    assert p["layer2_0"]["down_conv"]["w"].shape == (1, 1, 64, 128) and "down_conv" not in p["layer1_0"]
    w = np.asarray(p["layer4_1"]["conv2"]["w"])  # torchvision: kaiming normal, fan_out, relu
    assert abs(w.std() / math.sqrt(2 / (512 * 9)) - 1) < 0.02 and abs(w.mean()) < 1e-3
    x = jnp.asarray(RNG.uniform(-1, 1, size=(1, 2, 32, 32, 3)), jnp.float32)
    pa = {k: v for k, v in p.items() if k != "spatial_softmax"}
    fa, fs = jax.jit(lambda pa, p, x: (enc.resnet18_gn_apply(pa, x), enc.resnet18_gn_apply(p, x)))(pa, p, x)
    assert fa.shape == (1, 2, 512) and fs.shape == (1, 2, 8)
    assert np.all(np.isfinite(np.asarray(fa))) and np.all(np.abs(np.asarray(fs)) <= 1)
    assert float(jnp.abs(fa[0, 0] - fa[0, 1]).max()) > 0  # different images, different features


def test_small_cnn_shapes():
    params = enc.small_cnn_init(jax.random.PRNGKey(0))
    x = jnp.asarray(RNG.uniform(-1, 1, size=(2, 2, 64, 64, 3)), jnp.float32)
    f = jax.jit(enc.small_cnn_apply)(params, x)
    assert f.shape == (2, 2, 64) and f.dtype == jnp.float32
    direct = enc.small_cnn_apply(params, x.reshape(4, 64, 64, 3)).reshape(2, 2, 64)
    np.testing.assert_allclose(np.asarray(f), np.asarray(direct), rtol=1e-5, atol=1e-6)
    pavg = enc.small_cnn_init(jax.random.PRNGKey(1), pool="avgpool", feature_dim=16)
    assert enc.small_cnn_apply(pavg, x[0]).shape == (2, 16)
    with pytest.raises(ValueError, match="feature"):
        enc.resnet18_gn_init(jax.random.PRNGKey(0), feature="max")
