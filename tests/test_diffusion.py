"""Diffusion numerics against float64 numpy references (schedule, add_noise, DDIM, DDPM, CFG)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.diffusion import (Guidance, add_noise, betas_for, cfg_mix, ddim_step, ddim_timesteps,
                                 ddpm_mean_var, ddpm_step, guidance_from_config, guidance_lambda,
                                 make_guidance, make_schedule, sample)

N = 100


@pytest.fixture(scope="module")
def sched():
    return make_schedule(N, "squaredcos_cap_v2")


@pytest.fixture(scope="module")
def abar64():
    return np.cumprod(1.0 - betas_for("squaredcos_cap_v2", N))


# ---------------------------------------------------------------------------------------------
# schedule
# ---------------------------------------------------------------------------------------------


def _np_cos_betas(n: int, max_beta: float = 0.999) -> np.ndarray:
    f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    return np.array([min(1 - f((i + 1) / n) / f(i / n), max_beta) for i in range(n)])


@pytest.mark.parametrize("n", [10, 100, 1000])
def test_cosine_betas_match_numpy_formula(n):
    b = betas_for("squaredcos_cap_v2", n)
    assert b.dtype == np.float64 and b.shape == (n,)
    np.testing.assert_allclose(b, _np_cos_betas(n), rtol=1e-12, atol=1e-15)
    # the last beta hits the cap (abar(1) = cos(pi/2)^2 ~ 0)
    assert b[-1] == pytest.approx(0.999)
    assert np.all(b > 0) and np.all(b <= 0.999)


def test_alphas_cumprod_monotone_in_unit_interval(sched, abar64):
    ab = np.asarray(sched.alphas_cumprod)
    assert ab.dtype == np.float32 and ab.shape == (N,)
    assert np.all(np.diff(ab) < 0)
    assert np.all(ab > 0) and np.all(ab <= 1)
    np.testing.assert_allclose(ab, abar64, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(sched.alphas), 1 - betas_for("squaredcos_cap_v2", N),
                               rtol=1e-6)
    # abar_k follows the cosine alpha-bar ratio f((k+1)/N) / f(0) wherever beta is not capped
    f = lambda t: np.cos((t + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
    k = np.arange(N - 1)
    np.testing.assert_allclose(abar64[:-1], f((k + 1) / N) / f(0.0), rtol=1e-9)


def test_linear_and_scaled_linear_betas():
    np.testing.assert_allclose(betas_for("linear", 5), [1e-4, 0.005075, 0.01005, 0.015025, 0.02])
    sl = betas_for("scaled_linear", 7, beta_start=1e-4, beta_end=0.012)
    np.testing.assert_allclose(np.sqrt(sl), np.linspace(0.01, math.sqrt(0.012), 7), rtol=1e-12)


def test_bad_schedule_settings_raise():
    with pytest.raises(ConfigError, match="beta_schedule"):
        betas_for("cosine", 100)
    with pytest.raises(ConfigError, match="num_train_steps"):
        make_schedule(0)


def test_add_noise_matches_numpy(sched, abar64):
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, (5, 16, 7)).astype(np.float32)
    noise = rng.standard_normal((5, 16, 7)).astype(np.float32)
    k = np.array([0, 1, 50, 98, 99])
    got = np.asarray(add_noise(sched, jnp.asarray(x0), jnp.asarray(noise), jnp.asarray(k)))
    a = abar64[k][:, None, None]
    want = np.sqrt(a) * x0.astype(np.float64) + np.sqrt(1 - a) * noise
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert got.dtype == np.float32


# ---------------------------------------------------------------------------------------------
# DDIM / DDPM single steps
# ---------------------------------------------------------------------------------------------


def test_ddim_timesteps_leading_spacing():
    np.testing.assert_array_equal(ddim_timesteps(100, 10), np.arange(90, -1, -10))
    np.testing.assert_array_equal(ddim_timesteps(100, 8), [84, 72, 60, 48, 36, 24, 12, 0])
    np.testing.assert_array_equal(ddim_timesteps(100, 100), np.arange(99, -1, -1))
    np.testing.assert_array_equal(ddim_timesteps(100, 1), [0])
    for bad in (0, 101):
        with pytest.raises(ConfigError, match="num_inference_steps"):
            ddim_timesteps(100, bad)


def _np_ddim(ab, eps, k, kp, x, clip, final=1.0):
    a_t = ab[k]
    a_p = ab[kp] if kp >= 0 else final
    x0 = (x - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t)
    if clip:
        x0 = np.clip(x0, -1, 1)
    return np.sqrt(a_p) * x0 + np.sqrt(1 - a_p) * eps


@pytest.mark.parametrize("clip", [True, False])
@pytest.mark.parametrize("k,kp", [(90, 80), (10, 0), (0, -10)])
def test_ddim_step_matches_numpy(sched, abar64, clip, k, kp):
    rng = np.random.default_rng(k)
    x = (2.0 * rng.standard_normal((3, 16, 7))).astype(np.float32)
    eps = rng.standard_normal((3, 16, 7)).astype(np.float32)
    if clip:  # the data must actually exercise the clip
        x0_hat = (x - np.sqrt(1 - abar64[k]) * eps) / np.sqrt(abar64[k])
        assert np.mean(np.abs(x0_hat) > 1) > 0.2
    got = np.asarray(ddim_step(sched, jnp.asarray(eps), k, kp, jnp.asarray(x), clip_sample=clip))
    want = _np_ddim(abar64, eps.astype(np.float64), k, kp, x.astype(np.float64), clip)
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)


def test_ddim_final_step_alpha_one_vs_abar0(sched, abar64):
    x = jnp.full((2, 4, 7), 0.3)
    eps = jnp.full((2, 4, 7), -0.5)
    one = np.asarray(ddim_step(sched, eps, 0, -1, x, clip_sample=False))
    a0 = np.asarray(ddim_step(sched, eps, 0, -1, x, clip_sample=False, set_alpha_to_one=False))
    # set_alpha_to_one: the last step returns the predicted x0 itself
    x0_hat = (0.3 + 0.5 * np.sqrt(1 - abar64[0])) / np.sqrt(abar64[0])
    np.testing.assert_allclose(one, x0_hat, rtol=1e-5)
    np.testing.assert_allclose(a0, _np_ddim(abar64, -0.5, 0, -1, 0.3, False, final=abar64[0]),
                               rtol=1e-5)
    assert not np.allclose(one, a0)


def test_ddim_step_per_row_k_equals_rowwise_calls(sched):
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal((3, 16, 7)), jnp.float32)
    eps = jnp.asarray(rng.standard_normal((3, 16, 7)), jnp.float32)
    k, kp = jnp.array([90, 40, 5]), jnp.array([80, 30, -5])
    batched = np.asarray(ddim_step(sched, eps, k, kp, x))
    for i in range(3):
        row = ddim_step(sched, eps[i:i + 1], int(k[i]), int(kp[i]), x[i:i + 1])
        np.testing.assert_allclose(batched[i:i + 1], np.asarray(row), rtol=1e-6, atol=1e-6)


def _np_ddpm(ab, eps, k, x, clip, vtype):
    a_t = ab[k]
    a_p = ab[k - 1] if k > 0 else 1.0
    alpha, beta = a_t / a_p, 1 - a_t / a_p
    x0 = (x - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t)
    if clip:
        x0 = np.clip(x0, -1, 1)
    mean = np.sqrt(a_p) * beta / (1 - a_t) * x0 + np.sqrt(alpha) * (1 - a_p) / (1 - a_t) * x
    var = max((1 - a_p) / (1 - a_t) * beta, 1e-20) if vtype == "fixed_small" else beta
    return mean, (var if k > 0 else 0.0)


@pytest.mark.parametrize("vtype", ["fixed_small", "fixed_large"])
@pytest.mark.parametrize("k", [99, 50, 1, 0])
def test_ddpm_mean_var_and_step_match_numpy(sched, abar64, vtype, k):
    rng = np.random.default_rng(10 + k)
    x = (1.5 * rng.standard_normal((2, 16, 7))).astype(np.float32)
    eps = rng.standard_normal((2, 16, 7)).astype(np.float32)
    mean, var = ddpm_mean_var(sched, jnp.asarray(eps), k, jnp.asarray(x), variance_type=vtype)
    want_m, want_v = _np_ddpm(abar64, eps.astype(np.float64), k, x.astype(np.float64), True, vtype)
    np.testing.assert_allclose(np.asarray(mean), want_m, rtol=2e-4, atol=2e-4)
    np.testing.assert_allclose(np.broadcast_to(np.asarray(var), x.shape), want_v, rtol=1e-4,
                               atol=1e-12)
    key = jax.random.PRNGKey(k)
    xp = np.asarray(ddpm_step(sched, jnp.asarray(eps), k, jnp.asarray(x), key, variance_type=vtype))
    z = np.asarray(jax.random.normal(key, x.shape))
    np.testing.assert_allclose(xp, want_m + np.sqrt(want_v) * z, rtol=2e-4, atol=2e-4)
    if k == 0:
        np.testing.assert_allclose(xp, np.asarray(mean), rtol=0, atol=0)


def test_ddpm_fixed_small_variance_is_posterior_variance(abar64, sched):
    # beta_tilde_k = (1 - abar_{k-1}) / (1 - abar_k) * beta_k, strictly below beta_k for k >= 1
    b = betas_for("squaredcos_cap_v2", N)
    k = 40
    _, var = ddpm_mean_var(sched, jnp.zeros((1, 1)), k, jnp.zeros((1, 1)))
    want = (1 - abar64[k - 1]) / (1 - abar64[k]) * b[k]
    assert float(var.ravel()[0]) == pytest.approx(want, rel=1e-4)
    assert want < b[k]


def test_bad_sampler_settings_raise(sched):
    with pytest.raises(ConfigError, match="variance_type"):
        ddpm_mean_var(sched, jnp.zeros((1, 1)), 3, jnp.zeros((1, 1)), variance_type="learned")
    with pytest.raises(ConfigError, match="sampler"):
        sample(lambda x, k: x, sched, jnp.zeros((1, 1)), None, method="euler")
    with pytest.raises(ConfigError, match="ddpm"):
        sample(lambda x, k: x, sched, jnp.zeros((1, 1)), None, method="ddpm")


# ---------------------------------------------------------------------------------------------
# The whole sampler on a known Gaussian: eps* is analytic, so samples must follow N(mu, sigma^2)
# ---------------------------------------------------------------------------------------------

MU, SIGMA, B = 0.5, 0.3, 20000


def _gauss_eps(ab):
    """E[eps | x_k] for x0 ~ N(MU, SIGMA^2): sqrt(1-a) (x - sqrt(a) MU) / (a SIGMA^2 + 1 - a)."""
    def eps_fn(x, k):
        a = ab[k]
        return jnp.sqrt(1 - a) * (x - jnp.sqrt(a) * MU) / (a * SIGMA ** 2 + 1 - a)
    return eps_fn


def _np_affine_ddim(ab, ts, ratio, m, v):
    """Propagate mean m and variance v of x exactly through the (affine) DDIM steps, float64."""
    for k in ts:
        kp = k - ratio
        a, ap = ab[k], (ab[kp] if kp >= 0 else 1.0)
        g = np.sqrt(1 - a) / (a * SIGMA ** 2 + 1 - a)  # eps = g (x - sqrt(a) MU)
        # x0_hat = (x - sqrt(1-a) eps) / sqrt(a); x_prev = sqrt(ap) x0_hat + sqrt(1-ap) eps
        cx = (np.sqrt(ap) * (1 - np.sqrt(1 - a) * g) / np.sqrt(a)) + np.sqrt(1 - ap) * g
        c0 = (np.sqrt(ap) * np.sqrt(1 - a) * g / np.sqrt(a) - np.sqrt(1 - ap) * g) * np.sqrt(a) * MU
        m, v = cx * m + c0, cx ** 2 * v
    return m, v


@pytest.fixture(scope="module")
def gauss_runs(sched):
    ab = sched.alphas_cumprod
    eps_fn = _gauss_eps(ab)
    xT = jax.random.normal(jax.random.PRNGKey(0), (B, 1, 1))

    @jax.jit
    def runs(xT, key):
        d10 = sample(eps_fn, sched, xT, None, method="ddim", num_inference_steps=10,
                     clip_sample=False)
        d100 = sample(eps_fn, sched, xT, None, method="ddim", num_inference_steps=100,
                      clip_sample=False)
        p = sample(eps_fn, sched, xT, key, method="ddpm", clip_sample=False)
        return d10, d100, p

    return [np.asarray(r, np.float64).ravel() for r in runs(xT, jax.random.PRNGKey(1))]


def test_ddim10_matches_exact_affine_propagation(gauss_runs, abar64):
    d10 = gauss_runs[0]
    m, v = _np_affine_ddim(abar64, ddim_timesteps(N, 10), N // 10, 0.0, 1.0)
    assert abs(d10.mean() - m) < 4 * math.sqrt(v / B)
    assert d10.std() == pytest.approx(math.sqrt(v), rel=0.02)
    # and the 10-step sampler lands near the data distribution (documented: std shrinks ~18 %)
    assert abs(d10.mean() - MU) < 0.03
    assert 0.75 * SIGMA < d10.std() < 1.0 * SIGMA


def test_ddim100_and_ddpm_recover_the_gaussian(gauss_runs):
    _, d100, p = gauss_runs
    se = SIGMA / math.sqrt(B)
    assert abs(d100.mean() - MU) < 4 * se + 0.005
    assert d100.std() == pytest.approx(SIGMA, rel=0.03)
    assert abs(p.mean() - MU) < 4 * se + 0.005
    assert p.std() == pytest.approx(SIGMA, rel=0.06)  # fixed_small variance shrinks it slightly
    # DDPM is stochastic: distinct x_T -> distinct, not collapsed samples; DDIM is a bijection
    assert np.corrcoef(d100, p)[0, 1] < 0.95


def test_wrong_eps_is_detected(sched):
    # the Gaussian check can fail: an eps for a different mean gives a different sample mean
    ab = sched.alphas_cumprod

    def eps_fn(x, k):
        a = ab[k]
        return jnp.sqrt(1 - a) * (x - jnp.sqrt(a) * (MU + 0.2)) / (a * SIGMA ** 2 + 1 - a)

    xT = jax.random.normal(jax.random.PRNGKey(0), (2000, 1, 1))
    out = np.asarray(jax.jit(lambda x: sample(eps_fn, sched, x, None, clip_sample=False))(xT))
    assert abs(out.mean() - MU) > 0.1


def test_sample_traces_eps_fn_once_with_int32_scalar_k(sched):
    seen = []

    def eps_fn(x, k):
        seen.append((k.shape, k.dtype))
        return jnp.zeros_like(x)

    for method in ("ddim", "ddpm"):
        seen.clear()
        jaxpr = jax.make_jaxpr(lambda x, key: sample(eps_fn, sched, x, key, method=method))(
            jnp.zeros((2, 16, 7)), jax.random.PRNGKey(0))
        assert seen == [((), jnp.int32)]
        assert "scan" in str(jaxpr)


@pytest.mark.parametrize("method", ["ddim", "ddpm"])
def test_unrolled_sampler_gives_the_same_samples(sched, method):
    eps_fn = _gauss_eps(sched.alphas_cumprod)
    xT = jax.random.normal(jax.random.PRNGKey(3), (64, 4, 2))
    run = jax.jit(lambda x, key, u: sample(eps_fn, sched, x, key, method=method, unroll=u), static_argnums=2)
    ref = np.asarray(run(xT, jax.random.PRNGKey(4), 1))
    for u in (2, 10):
        np.testing.assert_allclose(np.asarray(run(xT, jax.random.PRNGKey(4), u)), ref, rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError, match="sampler_unroll"):
        sample(eps_fn, sched, xT, None, unroll=0)


def test_sample_with_clip_stays_in_range_and_visits_ddim_steps(sched):
    visited = []

    def eps_fn(x, k):
        jax.debug.callback(lambda kk: visited.append(int(kk)), k)
        return -x  # pushes x0_hat far outside [-1, 1]

    x = 3.0 * jnp.ones((2, 4, 7))
    out = np.asarray(jax.jit(lambda x: sample(eps_fn, sched, x, None))(x))
    assert visited == list(range(90, -1, -10))
    assert np.all(np.abs(out) <= 1.0 + 1e-6)  # the last DDIM step returns the clipped x0_hat


# ---------------------------------------------------------------------------------------------
# Classifier-free guidance
# ---------------------------------------------------------------------------------------------


def _sigmoid_ref(s, lambda_max, s_t0, tau):
    """The paper's eq. 2 in float64: lambda_max / (1 + exp(-(S_t - S_t0) / tau))."""
    return lambda_max / (1.0 + np.exp(-(np.asarray(s, np.float64) - s_t0) / tau))


def test_guidance_lambda_values():
    s0, lm = 250.0, 1.7
    lam = lambda s, **kw: np.asarray(guidance_lambda(jnp.asarray(s), make_guidance(  # noqa: E731
        kw.get("lambda_max", lm), s0, kw.get("tau", 1.0), kw.get("mode", "sigmoid"))))
    assert lam(250.0) == pytest.approx(lm / 2)
    assert lam(250.0 - 50) == pytest.approx(0.0, abs=1e-15 + lm * 2e-22)
    assert lam(250.0 + 50) == pytest.approx(lm, rel=1e-6)
    s = np.arange(0, 600, 7.0)
    np.testing.assert_allclose(lam(s), _sigmoid_ref(s, lm, s0, 1.0), rtol=1e-5, atol=1e-30)
    np.testing.assert_allclose(lam(s, tau=40.0), _sigmoid_ref(s, lm, s0, 40.0), rtol=1e-5)
    assert lam(s0 + 40.0, tau=40.0) == pytest.approx(lm / (1 + math.exp(-1)), rel=1e-6)
    np.testing.assert_array_equal(lam(s, mode="constant"), np.full(s.shape, lm, np.float32))
    np.testing.assert_array_equal(lam(s, lambda_max=3.25, mode="constant"), np.full(s.shape, 3.25, np.float32))
    # integer S_t and extreme distances are fine (no overflow to nan)
    out = np.asarray(guidance_lambda(jnp.array([0, 10 ** 6], jnp.int32), make_guidance(1.1, s0, 1.0)))
    assert np.all(np.isfinite(out)) and out[0] == 0.0 and out[1] == pytest.approx(1.1)
    # monotone non-decreasing in S_t
    assert np.all(np.diff(lam(s, tau=20.0)) >= 0)


def test_guidance_values_are_traced_arguments():
    """A vmapped batch of schedules in one compiled call equals the float64 sigmoid of each,
    and new values compile nothing (lambda_max, s_t0 and tau are leaves, mode is static)."""
    calls = []

    @jax.jit
    def f(s, g):
        calls.append(1)  # runs once per trace
        return guidance_lambda(s, g)

    s = jnp.arange(0.0, 120.0, 3.0)
    gs = Guidance(jnp.array([0.5, 1.1, 4.0]), jnp.array([10.0, 60.0, 90.0]), jnp.array([1.0, 5.0, 20.0]))
    out = np.asarray(jax.vmap(lambda g: f(s, g))(gs))
    for i, (lm, s0, tau) in enumerate(zip([0.5, 1.1, 4.0], [10.0, 60.0, 90.0], [1.0, 5.0, 20.0])):
        np.testing.assert_allclose(out[i], _sigmoid_ref(s, lm, s0, tau), rtol=1e-5, atol=1e-7)
    n = len(calls)
    f(s, make_guidance(2.0, 30.0, 3.0))
    f(s, make_guidance(0.3, 70.0, 9.0))
    assert len(calls) == n + 1  # the unbatched shape traced once, then reused for other values
    f(s, make_guidance(0.3, 70.0, 9.0, "constant"))
    assert len(calls) == n + 2  # another mode is another program
    leaves, _ = jax.tree_util.tree_flatten(make_guidance(1.0, 2.0, 3.0, "constant"))
    assert leaves == [1.0, 2.0, 3.0]


def test_guidance_bad_settings():
    with pytest.raises(ConfigError, match="lambda_mode"):
        make_guidance(1.0, 0.0, 1.0, "linear")
    with pytest.raises(ConfigError, match="tau"):
        make_guidance(1.0, 0.0, 0.0)
    with pytest.raises(ConfigError, match="lambda_max"):
        make_guidance(-1.0, 0.0, 1.0)
    with pytest.raises(ConfigError, match="s_t0"):
        guidance_from_config(get_config("tiny").policy)  # unresolved (no dataset yet)
    g = guidance_from_config(get_config("tiny", ["s_t0=33", "lambda_max=2.5", "tau=4",
                                                 "lambda_mode=constant"]).policy)
    assert (g.lambda_max, g.s_t0, g.tau, g.mode) == (2.5, 33.0, 4.0, "constant")


def test_cfg_mix_per_row_matches_numpy():
    rng = np.random.default_rng(4)
    ec = rng.standard_normal((3, 16, 7)).astype(np.float32)
    eu = rng.standard_normal((3, 16, 7)).astype(np.float32)
    lam = np.array([0.0, 1.0, 1.1], np.float32)
    got = np.asarray(cfg_mix(jnp.asarray(ec), jnp.asarray(eu), jnp.asarray(lam)))
    want = lam[:, None, None].astype(np.float64) * ec + (1 - lam[:, None, None]) * eu
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(got[0], eu[0])
    np.testing.assert_array_equal(got[1], ec[1])
    # a scalar lambda applies to every row
    np.testing.assert_allclose(np.asarray(cfg_mix(jnp.asarray(ec), jnp.asarray(eu), 0.25)),
                               0.25 * ec + 0.75 * eu, rtol=1e-6, atol=1e-6)
