"""AdamW, schedules, clipping and EMA against float64 numpy / torch-formula references."""

from __future__ import annotations

import math


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfgdp_jax.config import ConfigError
from cfgdp_jax.optim import (adamw, clip_by_global_norm, constant, default_decay_mask,
                             ema_decay, ema_init, ema_update, global_norm, linear_warmup,
                             warmup_cosine)


def _params(rng):
    return {"dense": {"w": rng.standard_normal((4, 3)), "b": rng.standard_normal(3)},
            "scale": rng.standard_normal(5)}


def _to_jnp(tree, dtype=jnp.float32):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)


class NpAdamW:
    """torch.optim.AdamW (amsgrad=False, maximize=False) over dicts of float64 arrays."""

    def __init__(self, lr_fn, b1, b2, eps, wd):
        self.lr_fn, self.b1, self.b2, self.eps, self.wd = lr_fn, b1, b2, eps, wd
        self.t, self.m, self.v = 0, None, None

    def step(self, params, grads, mask):
        flat_p, tdef = jax.tree_util.tree_flatten(params)
        flat_g = tdef.flatten_up_to(grads)
        flat_d = tdef.flatten_up_to(mask)
        if self.m is None:
            self.m = [np.zeros_like(p) for p in flat_p]
            self.v = [np.zeros_like(p) for p in flat_p]
        lr = self.lr_fn(self.t)
        self.t += 1
        out = []
        for i, (p, g, d) in enumerate(zip(flat_p, flat_g, flat_d)):
            p = p * (1 - lr * self.wd) if d else p.copy()
            self.m[i] = self.b1 * self.m[i] + (1 - self.b1) * g
            self.v[i] = self.b2 * self.v[i] + (1 - self.b2) * g * g
            bc1, bc2 = 1 - self.b1 ** self.t, 1 - self.b2 ** self.t
            denom = np.sqrt(self.v[i]) / math.sqrt(bc2) + self.eps
            out.append(p - (lr / bc1) * self.m[i] / denom)
        return jax.tree_util.tree_unflatten(tdef, out)


def test_adamw_steps_match_numpy_torch_formula():
    rng = np.random.default_rng(0)
    p64 = _params(rng)
    sched = warmup_cosine(1e-2, 2, 10)
    lr_np = lambda s: 1e-2 * s / 2 if s < 2 else 1e-2 * 0.5 * (1 + math.cos(math.pi * (s - 2) / 8))  # noqa: E731
    opt = adamw(sched, b1=0.95, b2=0.999, eps=1e-8, weight_decay=0.1, decay_mask=default_decay_mask)
    ref = NpAdamW(lr_np, 0.95, 0.999, 1e-8, 0.1)
    mask = {"dense": {"w": True, "b": False}, "scale": False}
    params = _to_jnp(p64)
    state = opt.init(params)
    update = jax.jit(opt.update)
    for i in range(5):
        g64 = jax.tree_util.tree_map(lambda x: rng.standard_normal(x.shape) * (i + 1), p64)
        params, state, stats = update(_to_jnp(g64), state, params)
        p64 = ref.step(p64, g64, mask)
        assert float(stats["lr"]) == pytest.approx(lr_np(i), rel=1e-6, abs=1e-12)
        gn = math.sqrt(sum(float(np.sum(x ** 2)) for x in jax.tree_util.tree_leaves(g64)))
        assert float(stats["grad_norm"]) == pytest.approx(gn, rel=1e-5)
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(np.asarray(a), b, rtol=2e-5,
                                                                       atol=2e-6), params, p64)
    assert int(state["step"]) == 5 and state["step"].dtype == jnp.int32
    # the first update ran with lr(0) = 0 (warmup from zero): the params moved only from step 2 on
    assert lr_np(0) == 0.0


def test_adamw_first_step_is_sign_like_with_bias_correction():
    # after one step with bias correction, |update| = lr * |g| / (|g| + eps') ~ lr per coordinate
    p = {"w": jnp.zeros((3, 2))}
    g = {"w": jnp.array([[1e-3, -2.0, 5.0], [0.1, -0.1, 7.0]]).T}
    opt = adamw(0.01, weight_decay=0.0)
    new, _, _ = opt.update(g, opt.init(p), p)
    np.testing.assert_allclose(np.asarray(new["w"]), -0.01 * np.sign(np.asarray(g["w"])),
                               rtol=1e-4)


def test_decay_mask_applies_weight_decay_only_where_true():
    # zero gradients: the Adam term is exactly 0, so only the decoupled decay moves params
    p = {"w": jnp.ones((2, 2)), "b": jnp.ones(2)}
    zeros = jax.tree_util.tree_map(jnp.zeros_like, p)
    lr, wd = 0.1, 0.5
    for mask_fn, want_b in ((default_decay_mask, 1.0), (None, 1 - lr * wd)):
        opt = adamw(lr, weight_decay=wd, decay_mask=mask_fn)
        new, _, _ = opt.update(zeros, opt.init(p), p)
        np.testing.assert_allclose(np.asarray(new["w"]), 1 - lr * wd, rtol=1e-7)
        np.testing.assert_allclose(np.asarray(new["b"]), want_b, rtol=1e-7)
    custom = lambda params: {"w": False, "b": True}  # noqa: E731
    opt = adamw(lr, weight_decay=wd, decay_mask=custom)
    new, _, _ = opt.update(zeros, opt.init(p), p)
    np.testing.assert_allclose(np.asarray(new["w"]), 1.0)
    np.testing.assert_allclose(np.asarray(new["b"]), 1 - lr * wd, rtol=1e-7)


def test_global_norm_and_clip_match_numpy():
    rng = np.random.default_rng(1)
    g64 = _params(rng)
    norm64 = math.sqrt(sum(float(np.sum(x ** 2)) for x in jax.tree_util.tree_leaves(g64)))
    g = _to_jnp(g64)
    assert float(global_norm(g)) == pytest.approx(norm64, rel=1e-6)
    assert float(global_norm({})) == 0.0
    clipped, n = clip_by_global_norm(g, 1.0)
    assert float(n) == pytest.approx(norm64, rel=1e-6)
    assert float(global_norm(clipped)) == pytest.approx(1.0, rel=1e-5)
    scale = 1.0 / (norm64 + 1e-6)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(np.asarray(a), b * scale,
                                                                   rtol=1e-6), clipped, g64)
    # inside the ball: unchanged, bit for bit
    same, _ = clip_by_global_norm(g, 10 * norm64)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)),
                           same, g)


def test_adamw_clip_norm_equals_adamw_on_clipped_grads():
    rng = np.random.default_rng(2)
    p = _to_jnp(_params(rng))
    g = _to_jnp(jax.tree_util.tree_map(lambda x: 10 * x, _params(rng)))
    a = adamw(1e-3, clip_norm=0.5)
    b = adamw(1e-3)
    # with clipping, the first step of Adam is scale-invariant; compare the second-order effect
    # through two steps with different gradient scales instead
    sa, sb = a.init(p), b.init(p)
    pa, pb = p, p
    for s in (1.0, 0.01):
        gs = jax.tree_util.tree_map(lambda x: s * x, g)
        gc, _ = clip_by_global_norm(gs, 0.5)
        pa, sa, st = a.update(gs, sa, pa)
        pb, sb, _ = b.update(gc, sb, pb)
        assert float(st["grad_norm"]) == pytest.approx(float(global_norm(gs)), rel=1e-6)
    jax.tree_util.tree_map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y),
                                                                   rtol=1e-6), pa, pb)
    # and clipping changed the result compared to no clipping at all
    pc, sc = p, b.init(p)
    for s in (1.0, 0.01):
        pc, sc, _ = b.update(jax.tree_util.tree_map(lambda x: s * x, g), sc, pc)
    assert not np.allclose(np.asarray(pa["scale"]), np.asarray(pc["scale"]), rtol=1e-4)


def test_bf16_params_keep_dtype_with_float32_moments():
    p = {"w": jnp.ones((3, 3), jnp.bfloat16)}
    opt = adamw(1e-2)
    s = opt.init(p)
    assert s["mu"]["w"].dtype == jnp.float32 and s["nu"]["w"].dtype == jnp.float32
    new, s2, _ = jax.jit(opt.update)({"w": jnp.full((3, 3), 1e-3, jnp.bfloat16)}, s, p)
    assert new["w"].dtype == jnp.bfloat16 and s2["nu"]["w"].dtype == jnp.float32
    assert float(s2["nu"]["w"][0, 0]) > 0  # a tiny g^2 that bf16 would also hold, but in f32


def test_state_is_plain_checkpointable_pytree(tmp_path):
    p = {"a": {"w": jnp.ones((2, 3))}, "b": jnp.zeros(4)}
    opt = adamw(1e-3)
    s = opt.init(p)
    assert set(s) == {"step", "mu", "nu"}
    flat, tdef = jax.tree_util.tree_flatten(s)
    path = tmp_path / "opt.npz"
    np.savez(path, *[np.asarray(x) for x in flat])
    with np.load(path, allow_pickle=False) as z:
        back = jax.tree_util.tree_unflatten(tdef, [jnp.asarray(z[f"arr_{i}"]) for i in range(len(flat))])
    p1, s1, _ = opt.update(p, back, p)
    p2, s2, _ = opt.update(p, s, p)
    jax.tree_util.tree_map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)),
                           (p1, s1), (p2, s2))


def test_adamw_solves_linear_regression():
    rng = np.random.default_rng(3)
    X = jnp.asarray(rng.standard_normal((64, 5)), jnp.float32)
    w_true = jnp.asarray(rng.standard_normal((5, 1)), jnp.float32)
    y = X @ w_true + 0.5
    params = {"w": jnp.zeros((5, 1)), "b": jnp.zeros(1)}
    opt = adamw(warmup_cosine(0.05, 20, 800, final_lr=1e-4), weight_decay=1e-4,
                decay_mask=default_decay_mask, clip_norm=10.0)

    def loss(p):
        return jnp.mean((X @ p["w"] + p["b"] - y) ** 2)

    @jax.jit
    def train(params):
        def body(carry, _):
            p, s = carry
            p, s, _ = opt.update(jax.grad(loss)(p), s, p)
            return (p, s), None
        (p, s), _ = jax.lax.scan(body, (params, opt.init(params)), None, length=800)
        return p

    p = train(params)
    assert float(loss(params)) > 1.0
    assert float(loss(p)) < 1e-5
    np.testing.assert_allclose(np.asarray(p["w"]), np.asarray(w_true), atol=5e-3)
    assert float(p["b"][0]) == pytest.approx(0.5, abs=5e-3)


def test_warmup_cosine_values():
    base, W, T = 1e-4, 500, 10500
    f = warmup_cosine(base, W, T)
    assert float(f(0)) == 0.0
    assert float(f(250)) == pytest.approx(base / 2, rel=1e-6)
    assert float(f(W)) == pytest.approx(base, rel=1e-6)
    assert float(f(W + (T - W) // 2)) == pytest.approx(base / 2, rel=1e-5)
    assert float(f(W + (T - W) // 4)) == pytest.approx(base * 0.5 * (1 + math.cos(math.pi / 4)),
                                                       rel=1e-5)
    assert float(f(T)) == pytest.approx(0.0, abs=1e-12)
    assert float(f(T + 1000)) == pytest.approx(0.0, abs=1e-12)  # stays at final_lr
    g = warmup_cosine(1.0, 10, 110, final_lr=0.1)
    assert float(g(10)) == pytest.approx(1.0)
    assert float(g(60)) == pytest.approx(0.55, rel=1e-6)
    assert float(g(110)) == pytest.approx(0.1, rel=1e-6)
    # diffusers' lambda, step by step
    s = np.arange(0, 120)
    want = [min(x / 10, 1.0) if x < 10 else 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1, (x - 10) / 100)))
            for x in s]
    np.testing.assert_allclose(np.asarray(jax.vmap(g)(jnp.asarray(s))), want, rtol=1e-5, atol=1e-7)
    # traced step (int32) works under jit
    assert float(jax.jit(f)(jnp.int32(W))) == pytest.approx(base, rel=1e-6)
    # no warmup
    assert float(warmup_cosine(2.0, 0, 100)(0)) == pytest.approx(2.0)


def test_other_schedules_and_bad_settings():
    assert float(constant(3e-4)(12345)) == pytest.approx(3e-4)
    lw = linear_warmup(1.0, 4)
    np.testing.assert_allclose([float(lw(i)) for i in range(7)], [0, .25, .5, .75, 1, 1, 1])
    with pytest.raises(ConfigError, match="warmup_steps"):
        warmup_cosine(1e-4, 600, 500)
    with pytest.raises(ConfigError, match="total_steps"):
        warmup_cosine(1e-4, 0, 0)
    with pytest.raises(ConfigError, match="base_lr"):
        warmup_cosine(-1.0, 0, 10)
    for kw, field in (({"b1": 1.0}, "b1"), ({"b2": -0.1}, "b2"), ({"eps": 0.0}, "eps"),
                      ({"weight_decay": -1.0}, "weight_decay"), ({"clip_norm": 0.0}, "clip_norm")):
        with pytest.raises(ConfigError, match=field):
            adamw(1e-3, **kw)
    with pytest.raises(ConfigError, match="lr"):
        adamw(-1e-3)


def _np_ema_decay(step, after=0, inv_gamma=1.0, power=0.75, lo=0.0, hi=0.9999):
    s = max(0, step - after - 1)
    if s <= 0:
        return 0.0
    return max(lo, min(1 - (1 + s / inv_gamma) ** -power, hi))


def test_ema_decay_matches_reference_formula():
    for step in (0, 1, 2, 3, 10, 100, 1000, 10 ** 5, 10 ** 6):
        assert float(ema_decay(step)) == pytest.approx(_np_ema_decay(step), rel=1e-6, abs=1e-7)
        assert float(ema_decay(step, update_after_step=5, power=2 / 3, inv_gamma=2.0)) == \
            pytest.approx(_np_ema_decay(step, 5, 2.0, 2 / 3), rel=1e-6, abs=1e-7)
    assert float(ema_decay(2)) == pytest.approx(1 - 2 ** -0.75, rel=1e-6)
    assert float(ema_decay(10 ** 7)) == pytest.approx(0.9999, rel=1e-7)  # max_value clip
    assert float(ema_decay(5, min_value=0.9)) == pytest.approx(0.9)  # 1 - 5**-0.75 = 0.70 < 0.9
    assert float(ema_decay(6, update_after_step=5)) == 0.0 and float(ema_decay(7, update_after_step=5)) > 0
    assert float(jax.jit(ema_decay)(jnp.int32(3))) == pytest.approx(_np_ema_decay(3), rel=1e-6)


def test_ema_update():
    ema = {"w": jnp.array([1.0, 2.0]), "n": jnp.array(3, jnp.int32)}
    new = {"w": jnp.array([3.0, -2.0]), "n": jnp.array(7, jnp.int32)}
    out = ema_update(ema, new, 0.75)
    np.testing.assert_allclose(np.asarray(out["w"]), [0.75 * 1 + 0.25 * 3, 0.75 * 2 - 0.25 * 2])
    assert int(out["n"]) == 7
    out0 = ema_update(ema, new, ema_decay(0))
    np.testing.assert_array_equal(np.asarray(out0["w"]), np.asarray(new["w"]))
    init = ema_init(new)
    assert init["w"] is not new["w"]
    np.testing.assert_array_equal(np.asarray(init["w"]), np.asarray(new["w"]))
    # a long run with constant params converges to them; with the decay schedule the EMA of a
    # linearly moving parameter lags behind it
    p = jnp.zeros(())
    e = ema_init(p)
    for step in range(200):
        p = p + 1.0
        e = ema_update(e, p, ema_decay(step))
    assert 100 < float(e) < 200
