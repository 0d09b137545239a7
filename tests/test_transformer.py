"""nn/transformer.py against float64 numpy references (tiny sizes)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfgdp_jax.nn import transformer as tf

B, LQ, LK, D, H, F = 2, 5, 6, 8, 2, 16


def np_params(p):
    return jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), p)


def np_linear(p, x):
    return x @ p["w"] + p["b"]


def np_layer_norm(p, x, eps=1e-5):
    m = x.mean(-1, keepdims=True)
    v = ((x - m) ** 2).mean(-1, keepdims=True)
    return (x - m) / np.sqrt(v + eps) * p["scale"] + p["bias"]


def np_mha(p, q_in, k_in, v_in, heads, valid=None):
    """valid: bool [B, Lq, Lk] or None."""
    b, lq, d = q_in.shape
    lk = k_in.shape[1]
    dh = d // heads
    q = np_linear(p["q"], q_in).reshape(b, lq, heads, dh)
    k = np_linear(p["k"], k_in).reshape(b, lk, heads, dh)
    v = np_linear(p["v"], v_in).reshape(b, lk, heads, dh)
    out = np.zeros((b, lq, heads, dh))
    for bi in range(b):
        for h in range(heads):
            for i in range(lq):
                logits = np.array([q[bi, i, h] @ k[bi, j, h] / math.sqrt(dh) for j in range(lk)])
                if valid is not None:
                    logits = np.where(valid[bi, i], logits, -np.inf)
                w = np.exp(logits - logits.max())
                w /= w.sum()
                out[bi, i, h] = (w[:, None] * v[bi, :, h]).sum(0)
    return np_linear(p["out"], out.reshape(b, lq, d))


def np_ffn(p, x):
    return np_linear(p["fc2"], np.maximum(np_linear(p["fc1"], x), 0.0))


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    return {
        "q": rng.normal(size=(B, LQ, D)).astype(np.float32),
        "kv": rng.normal(size=(B, LK, D)).astype(np.float32),
        "pos_q": rng.normal(size=(1, LQ, D)).astype(np.float32),
        "pos_k": rng.normal(size=(1, LK, D)).astype(np.float32),
        "pad": np.array([[False] * LK, [False, False, True, False, True, True]]),
    }


@pytest.fixture(scope="module")
def mha_params():
    return tf.mha_init(jax.random.PRNGKey(1), D)


def test_layer_norm_matches_numpy():
    rng = np.random.default_rng(3)
    x = rng.normal(2.0, 3.0, size=(4, 3, D)).astype(np.float32)
    p = {"scale": jnp.asarray(rng.normal(size=D), jnp.float32),
         "bias": jnp.asarray(rng.normal(size=D), jnp.float32)}
    got = np.asarray(tf.layer_norm_apply(p, jnp.asarray(x)))
    want = np_layer_norm(np_params(p), x.astype(np.float64))
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=1e-5)
    # the default params normalise: zero mean, unit variance per row
    y = np.asarray(tf.layer_norm_apply(tf.layer_norm_init(D), jnp.asarray(x)), np.float64)
    np.testing.assert_allclose(y.mean(-1), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.var(-1), 1.0, atol=1e-3)


def test_attention_unmasked_matches_numpy(data, mha_params):
    got = tf.mha_apply(mha_params, jnp.asarray(data["q"]), jnp.asarray(data["kv"]),
                       jnp.asarray(data["kv"]), num_heads=H)
    assert got.shape == (B, LQ, D)
    want = np_mha(np_params(mha_params), data["q"].astype(np.float64),
                  data["kv"].astype(np.float64), data["kv"].astype(np.float64), H)
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5, rtol=1e-5)


def test_attention_key_padding_matches_numpy(data, mha_params):
    pad = data["pad"]
    got = tf.mha_apply(mha_params, jnp.asarray(data["q"]), jnp.asarray(data["kv"]),
                       jnp.asarray(data["kv"]), num_heads=H, key_padding_mask=jnp.asarray(pad))
    valid = np.broadcast_to(~pad[:, None, :], (B, LQ, LK))
    want = np_mha(np_params(mha_params), data["q"].astype(np.float64),
                  data["kv"].astype(np.float64), data["kv"].astype(np.float64), H, valid)
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5, rtol=1e-5)
    # padded keys/values cannot influence the result
    kv2 = data["kv"].copy()
    kv2[pad] = 1e3
    got2 = tf.mha_apply(mha_params, jnp.asarray(data["q"]), jnp.asarray(kv2), jnp.asarray(kv2),
                        num_heads=H, key_padding_mask=jnp.asarray(pad))
    np.testing.assert_allclose(np.asarray(got2), np.asarray(got), atol=1e-5)
    # and the mask does matter for the batch row that has padding
    unmasked = tf.mha_apply(mha_params, jnp.asarray(data["q"]), jnp.asarray(data["kv"]),
                            jnp.asarray(data["kv"]), num_heads=H)
    assert np.abs(np.asarray(unmasked)[1] - np.asarray(got)[1]).max() > 1e-3
    np.testing.assert_allclose(np.asarray(unmasked)[0], np.asarray(got)[0], atol=1e-6)


def test_attention_causal_and_padding_match_numpy(data, mha_params):
    x = data["kv"]  # self-attention, L = LK
    pad = data["pad"]
    got = tf.mha_apply(mha_params, jnp.asarray(x), jnp.asarray(x), jnp.asarray(x), num_heads=H,
                       causal=True)
    tril = np.tril(np.ones((LK, LK), bool))
    want = np_mha(np_params(mha_params), *(x.astype(np.float64),) * 3, H,
                  np.broadcast_to(tril, (B, LK, LK)))
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5, rtol=1e-5)
    # causal: output i does not depend on inputs j > i
    x2 = x.copy()
    x2[:, 3:] += 5.0
    got2 = tf.mha_apply(mha_params, jnp.asarray(x2), jnp.asarray(x2), jnp.asarray(x2),
                        num_heads=H, causal=True)
    np.testing.assert_allclose(np.asarray(got2)[:, :3], np.asarray(got)[:, :3], atol=1e-5)
    assert np.abs(np.asarray(got2)[:, 3:] - np.asarray(got)[:, 3:]).max() > 1e-2
    # both masks together (row 1 keeps keys 0, 1, 3; every query still has key 0)
    both = tf.mha_apply(mha_params, jnp.asarray(x), jnp.asarray(x), jnp.asarray(x), num_heads=H,
                        causal=True, key_padding_mask=jnp.asarray(pad))
    valid = tril[None] & ~pad[:, None, :]
    want = np_mha(np_params(mha_params), *(x.astype(np.float64),) * 3, H, valid)
    np.testing.assert_allclose(np.asarray(both), want, atol=1e-5, rtol=1e-5)


def test_attention_fully_masked_row_is_finite(data, mha_params):
    pad = np.ones((B, LK), bool)
    out = tf.mha_apply(mha_params, jnp.asarray(data["q"]), jnp.asarray(data["kv"]),
                       jnp.asarray(data["kv"]), num_heads=H, key_padding_mask=jnp.asarray(pad))
    assert np.all(np.isfinite(np.asarray(out)))


def _np_encoder_layer(p, x, pos, heads, pre_norm):
    if pre_norm:
        h = np_layer_norm(p["norm1"], x)
        x = x + np_mha(p["self_attn"], h + pos, h + pos, h, heads)
        return x + np_ffn(p["ffn"], np_layer_norm(p["norm2"], x))
    x = np_layer_norm(p["norm1"], x + np_mha(p["self_attn"], x + pos, x + pos, x, heads))
    return np_layer_norm(p["norm2"], x + np_ffn(p["ffn"], x))


@pytest.mark.parametrize("pre_norm", [False, True])
def test_encoder_layer_matches_numpy(data, pre_norm):
    p = tf.encoder_layer_init(jax.random.PRNGKey(2), D, F)
    got = tf.encoder_layer_apply(p, jnp.asarray(data["kv"]), jnp.asarray(data["pos_k"]),
                                 num_heads=H, pre_norm=pre_norm)
    want = _np_encoder_layer(np_params(p), data["kv"].astype(np.float64),
                             data["pos_k"].astype(np.float64), H, pre_norm)
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-5, rtol=2e-5)


def test_decoder_layer_post_norm_matches_numpy(data):
    p = tf.decoder_layer_init(jax.random.PRNGKey(4), D, F)
    tgt, mem = data["q"], data["kv"]
    got = tf.decoder_layer_apply(p, jnp.asarray(tgt), jnp.asarray(mem),
                                 query_pos=jnp.asarray(data["pos_q"]),
                                 memory_pos=jnp.asarray(data["pos_k"]), num_heads=H)
    n = np_params(p)
    t, m = tgt.astype(np.float64), mem.astype(np.float64)
    qp, mp = data["pos_q"].astype(np.float64), data["pos_k"].astype(np.float64)
    t = np_layer_norm(n["norm1"], t + np_mha(n["self_attn"], t + qp, t + qp, t, H))
    t = np_layer_norm(n["norm2"], t + np_mha(n["cross_attn"], t + qp, m + mp, m, H))
    t = np_layer_norm(n["norm3"], t + np_ffn(n["ffn"], t))
    np.testing.assert_allclose(np.asarray(got), t, atol=2e-5, rtol=2e-5)


def test_stacks_equal_layer_by_layer(data):
    enc = tf.encoder_init(jax.random.PRNGKey(5), 3, D, F, final_norm=True)
    dec = tf.decoder_init(jax.random.PRNGKey(6), 2, D, F)
    assert tf.num_stacked_layers(enc) == 3 and tf.num_stacked_layers(dec) == 2
    w = np.asarray(enc["layers"]["ffn"]["fc1"]["w"])
    assert np.abs(w[0] - w[1]).max() > 1e-3  # every layer has its own initial weights
    x, pos = jnp.asarray(data["kv"]), jnp.asarray(data["pos_k"])
    pad = jnp.asarray(data["pad"])
    got = tf.encoder_apply(enc, x, pos, num_heads=H, key_padding_mask=pad)
    h = x
    for i in range(3):
        lp = jax.tree_util.tree_map(lambda a: a[i], enc["layers"])
        h = tf.encoder_layer_apply(lp, h, pos, num_heads=H, key_padding_mask=pad)
    h = tf.layer_norm_apply(enc["norm"], h)
    np.testing.assert_allclose(np.asarray(got), np.asarray(h), atol=1e-5)
    tgt = jnp.asarray(data["q"])
    got_d = tf.decoder_apply(dec, tgt, got, query_pos=jnp.asarray(data["pos_q"]), memory_pos=pos,
                             num_heads=H, memory_key_padding_mask=pad)
    t = tgt
    for i in range(2):
        lp = jax.tree_util.tree_map(lambda a: a[i], dec["layers"])
        t = tf.decoder_layer_apply(lp, t, got, query_pos=jnp.asarray(data["pos_q"]),
                                   memory_pos=pos, num_heads=H, memory_key_padding_mask=pad)
    np.testing.assert_allclose(np.asarray(got_d), np.asarray(tf.layer_norm_apply(dec["norm"], t)),
                               atol=1e-5)


def test_unrolled_and_rolled_stacks_agree(data, monkeypatch):
    """UNROLL_MAX_LAYERS only changes how the stack's loop is compiled: the same outputs and
    gradients, dropout included (each layer its own key), unrolled or as a rolled loop."""
    enc = tf.encoder_init(jax.random.PRNGKey(5), 2, D, F, final_norm=False)
    x, rng = jnp.asarray(data["kv"]), jax.random.PRNGKey(9)

    def run(p):
        return tf.encoder_apply(p, x, num_heads=H, dropout_rate=0.3, rng=rng)

    out = {}
    for n in (0, 2):
        monkeypatch.setattr(tf, "UNROLL_MAX_LAYERS", n)
        y, g = jax.value_and_grad(lambda p: jnp.sum(jnp.sin(run(p))))(enc)
        out[n] = (np.asarray(y), np.concatenate([np.ravel(a) for a in jax.tree_util.tree_leaves(g)]))
    np.testing.assert_allclose(out[0][0], out[2][0], rtol=1e-6)
    np.testing.assert_allclose(out[0][1], out[2][1], rtol=1e-4, atol=1e-6)


def test_dropout_only_with_key(data):
    p = tf.encoder_layer_init(jax.random.PRNGKey(7), D, F)
    x = jnp.asarray(data["kv"])
    a = tf.encoder_layer_apply(p, x, num_heads=H, dropout_rate=0.5)
    b = tf.encoder_layer_apply(p, x, num_heads=H, dropout_rate=0.0)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    c = tf.encoder_layer_apply(p, x, num_heads=H, dropout_rate=0.5, rng=jax.random.PRNGKey(0))
    assert np.abs(np.asarray(c) - np.asarray(b)).max() > 1e-2
    # inverted dropout keeps the mean
    y = tf.dropout(jnp.ones((20000,)), 0.3, jax.random.PRNGKey(1))
    assert abs(float(y.mean()) - 1.0) < 0.03
    assert abs(float((y == 0).mean()) - 0.3) < 0.02


@pytest.mark.parametrize("rate", [0.1, 0.5, 0.9])
def test_drop_mask_is_bernoulli(rate):
    """Every element dropped with probability `rate`, independently: the overall rate, each
    position's rate over many keys, neighbours and two keys' masks jointly (rate^2), all
    within 5 binomial standard deviations."""
    def close(frac, p, n):
        assert abs(frac - p) < 5 * math.sqrt(p * (1 - p) / n) + 1e-12, (frac, p, n)

    m = np.asarray(tf.drop_mask(jax.random.PRNGKey(3), (256, 64, 64), rate))
    assert m.dtype == bool and m.shape == (256, 64, 64)
    close(m.mean(), rate, m.size)
    flat = m.reshape(-1)
    close((flat[1:] & flat[:-1]).mean(), rate ** 2, flat.size - 1)  # consecutive indices
    close((m[:, :, 1:] & m[:, :, :-1]).mean(), rate ** 2, m[:, :, 1:].size)
    close((m[1:] & m[:-1]).mean(), rate ** 2, m[1:].size)  # 4096 indices apart
    # one position over 4000 keys: every position's rate, and two keys' masks jointly
    keys = jax.random.split(jax.random.PRNGKey(4), 4000)
    ms = np.asarray(jax.vmap(lambda k: tf.drop_mask(k, (8, 16), rate))(keys)).reshape(4000, -1)
    per_pos = ms.mean(0)
    assert np.all(np.abs(per_pos - rate) < 5 * math.sqrt(rate * (1 - rate) / 4000)), per_pos
    close((ms[1:] & ms[:-1]).mean(), rate ** 2, ms[1:].size)
    # typed keys (ACT's RBG keys) work the same
    mr = np.asarray(tf.drop_mask(jax.random.key(5, impl="rbg"), (100_000,), rate))
    close(mr.mean(), rate, mr.size)


def test_drop_mask_keys():
    """A key gives one mask (deterministic, also under jit); another key, another mask."""
    k = jax.random.PRNGKey(0)
    a = np.asarray(tf.drop_mask(k, (32, 66, 64), 0.1))
    b = np.asarray(jax.jit(lambda k: tf.drop_mask(k, (32, 66, 64), 0.1))(k))
    np.testing.assert_array_equal(a, b)
    k1, k2 = jax.random.split(k)
    c, d = (np.asarray(tf.drop_mask(kk, (32, 66, 64), 0.1)) for kk in (k1, k2))
    assert (a != c).mean() > 0.15 and (c != d).mean() > 0.15  # independent: 2 p (1 - p) = 0.18
    assert not tf.drop_mask(k, (1000,), 1e-12).any()
    with pytest.raises(ValueError, match="2\\^32"):
        tf.drop_mask(k, (2**16, 2**16), 0.1)


def test_sinusoidal_1d_matches_formula():
    L, d = 7, 10
    tab = tf.sinusoidal_position_1d(L, d)
    assert tab.shape == (L, d) and tab.dtype == np.float32
    for p in range(L):
        for j in range(d):
            ang = p / 10000 ** (2 * (j // 2) / d)
            want = math.sin(ang) if j % 2 == 0 else math.cos(ang)
            assert abs(tab[p, j] - want) < 1e-6
    # every position gets a distinct code
    dists = np.linalg.norm(tab[:, None] - tab[None], axis=-1)
    assert np.all(dists[~np.eye(L, dtype=bool)] > 1e-2)


def test_sine_2d_matches_detr_formula():
    h, w, d = 3, 4, 8
    emb = tf.sine_position_2d(h, w, d)
    assert emb.shape == (h, w, d)
    n = d // 2
    eps, scale = 1e-6, 2 * math.pi
    for i in range(h):
        for j in range(w):
            y = (i + 1) / (h + eps) * scale
            x = (j + 1) / (w + eps) * scale
            for k in range(n):
                t = 10000 ** (2 * (k // 2) / n)
                fy = math.sin(y / t) if k % 2 == 0 else math.cos(y / t)
                fx = math.sin(x / t) if k % 2 == 0 else math.cos(x / t)
                assert abs(emb[i, j, k] - fy) < 1e-5
                assert abs(emb[i, j, n + k] - fx) < 1e-5
    flat = emb.reshape(h * w, d)
    dists = np.linalg.norm(flat[:, None] - flat[None], axis=-1)
    assert np.all(dists[~np.eye(h * w, dtype=bool)] > 1e-3)
    with pytest.raises(ValueError):
        tf.sine_position_2d(2, 2, 7)
