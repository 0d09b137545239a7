"""Policies: normaliser, observation pipeline, the four diffusion variants, CFG sampling.

Models are micro-sized (one U-Net level, one conv layer, 32x32 images) so that each compiled
function takes seconds; compiled policies are shared through module fixtures.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.optim.adamw import adamw
from cfgdp_jax.policies import DataSpec, make_policy
from cfgdp_jax.policies import normalizer as nz
from cfgdp_jax.policies import observation as ob
from cfgdp_jax.diffusion.guidance import make_guidance

MICRO = ["image_height=32", "image_width=32", "crop_height=28", "crop_width=28",
         "encoder_channels=8", "encoder_dim=8", "down_dims=16", "n_groups=4",
         "diffusion_step_embed_dim=8", "step_embed_dim=4", "horizon=8", "action_horizon=4"]
SPEC = DataSpec(image_height=32, image_width=32, s_scale=600.0)
GUIDANCE = make_guidance(1.1, 50.0, 1.0)


def micro_cfg(name, *extra):
    return get_config("tiny", MICRO + [f"policy.name={name}", *extra])


@pytest.fixture(scope="module")
def policies():
    out = {}
    for name in ("dp", "cfgdp", "cfgdp-nocfg", "cfgdp-nostep"):
        pol = make_policy(micro_cfg(name, "p_uncond=0.25"), SPEC)
        out[name] = (pol, pol.init(jax.random.PRNGKey(0)))
    return out


def make_obs(b=3, t_o=2, seed=0, timestep=None):
    rng = np.random.default_rng(seed)
    ts = np.array([[10.0 * i, 10.0 * i + 1] for i in range(b)], np.float32) if timestep is None else timestep
    return {"head": jnp.asarray(rng.uniform(-1, 1, (b, t_o, 32, 32, 3)), jnp.float32),
            "wrist": jnp.asarray(rng.uniform(-1, 1, (b, t_o, 32, 32, 3)), jnp.float32),
            "qpos": jnp.asarray(rng.uniform(-1, 1, (b, t_o, 7)), jnp.float32),
            "timestep": jnp.asarray(ts, jnp.float32)}


# ----------------------------------------------------------------------------------------------
# Normaliser
# ----------------------------------------------------------------------------------------------


def test_normalizer_matches_float64_reference_and_round_trips():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 7)).astype(np.float32) * 3
    a = rng.normal(size=(200, 7)).astype(np.float32) + 5
    q[:, 6] = 0.25  # a constant joint: zero range must not blow up
    n = nz.fit_normalizer(q, a, (64, 64))
    lo, hi = q.astype(np.float64).min(0), q.astype(np.float64).max(0)
    ref = 2 * (q - lo) / np.where(hi - lo > 0, hi - lo, 1) - 1
    ref[:, 6] = 0.0  # constant dimension -> centred at 0
    got = np.asarray(nz.normalize_qpos(n, jnp.asarray(q)))
    np.testing.assert_allclose(got, ref, atol=1e-5)
    an = np.asarray(nz.normalize_action(n, jnp.asarray(a)))
    assert an.min() >= -1 - 1e-5 and an.max() <= 1 + 1e-5
    np.testing.assert_allclose(an.min(0), -1, atol=1e-5)
    np.testing.assert_allclose(an.max(0), 1, atol=1e-5)
    back = np.asarray(nz.unnormalize_action(n, jnp.asarray(an)))
    np.testing.assert_allclose(back, a, rtol=1e-5, atol=1e-5)
    n2 = nz.from_dict(nz.to_dict(n))
    for f in ("qpos_scale", "qpos_offset", "action_scale", "action_offset"):
        np.testing.assert_array_equal(getattr(n2, f), getattr(n, f))
    img = jnp.array([[0, 255, 128]], jnp.uint8)
    np.testing.assert_allclose(np.asarray(nz.normalize_image(img)), [[-1, 1, 128 / 127.5 - 1]], atol=1e-6)


def test_constant_action_dimension_unnormalises_to_its_constant():
    """A joint the demonstrations never move (upper_arm_roll) gets exactly its constant back,
    whatever the network predicts there; the other dimensions are untouched."""
    rng = np.random.default_rng(2)
    a = rng.uniform(-1, 1, size=(100, 7)).astype(np.float32)
    a[:, 2] = 0.0
    n = nz.fit_normalizer(a, a, (64, 64))
    assert n.action_fixed.tolist() == [False, False, True, False, False, False, False]
    pred = jnp.asarray(rng.uniform(-1.3, 1.3, size=(5, 16, 7)).astype(np.float32))
    out = np.asarray(nz.unnormalize_action(n, pred))
    np.testing.assert_array_equal(out[..., 2], 0.0)
    lo, hi = a.min(0), a.max(0)
    ref = (np.asarray(pred) + 1) / 2 * (hi - lo) + lo
    np.testing.assert_allclose(np.delete(out, 2, -1), np.delete(ref, 2, -1), atol=1e-5)
    n2 = nz.from_dict(nz.to_dict(n))
    np.testing.assert_array_equal(n2.action_fixed, n.action_fixed)
    # Normalisers saved before the field existed load as "nothing fixed".
    d = nz.to_dict(n)
    del d["action_fixed"]
    assert not nz.from_dict(d).action_fixed.any()


def test_qpos_of_a_constant_command_joint_is_not_amplified():
    """upper_arm_roll is commanded 0 in every demo, so its qpos only shows tracking jitter
    (+-0.0025 rad on data/screw). Min-max scaling made that a x400 full-range input which the
    network read (0.0025 rad moved predicted shoulder-yaw targets by 0.17 rad) and which
    closed-loop drift (0.01-0.1 rad) pushed to +-4..40; it must get unit scale, centred."""
    rng = np.random.default_rng(3)
    a = rng.uniform(-1, 1, size=(100, 7)).astype(np.float32)
    a[:, 2] = 0.0
    q = a + rng.normal(0, 0.01, size=a.shape).astype(np.float32)
    q[:, 2] = rng.uniform(-0.0025, 0.0025, size=100).astype(np.float32)
    n = nz.fit_normalizer(q, a, (64, 64))
    assert float(n.qpos_scale[2]) == 1.0
    mid = (q[:, 2].astype(np.float64).min() + q[:, 2].max()) / 2
    drift = np.zeros((1, 7), np.float32)
    drift[0, 2] = 0.1
    got = np.asarray(nz.normalize_qpos(n, jnp.asarray(drift)))[0, 2]
    np.testing.assert_allclose(got, 0.1 - mid, atol=1e-6)
    # the joints that move keep their min-max scaling
    lo, hi = q.min(0), q.max(0)
    np.testing.assert_allclose(np.delete(n.qpos_scale, 2), np.delete(2 / (hi - lo), 2), rtol=1e-5)


def test_normalizer_refuses_wrong_image_size_and_bad_dict():
    n = nz.fit_normalizer(np.zeros((2, 7)), np.zeros((2, 7)), (64, 64))
    with pytest.raises(ConfigError, match="sim.image_height"):
        nz.check_image_size(n, (96, 96, 3), "observation.head")
    with pytest.raises(ConfigError, match="normalizer"):
        nz.from_dict({"qpos_scale": [1.0]})


# ----------------------------------------------------------------------------------------------
# Observation pipeline
# ----------------------------------------------------------------------------------------------


def test_crops_and_step_features():
    img = jnp.arange(2 * 2 * 6 * 6 * 1, dtype=jnp.float32).reshape(2, 2, 6, 6, 1)
    c = ob.center_crop(img, 4, 4)
    np.testing.assert_array_equal(np.asarray(c), np.asarray(img)[:, :, 1:5, 1:5])
    r = np.asarray(ob.random_crop(jax.random.PRNGKey(3), img, 4, 4))
    full = np.asarray(img)
    for b in range(2):  # every crop is a window of its own sample, the same for both frames
        hits = [(y, x) for y in range(3) for x in range(3)
                if np.array_equal(r[b], full[b, :, y:y + 4, x:x + 4])]
        assert len(hits) == 1
    offsets = {tuple(np.asarray(ob.random_crop(jax.random.PRNGKey(k), img, 4, 4))[0, 0, 0, :, 0])
               for k in range(20)}
    assert len(offsets) > 3  # offsets really vary with the key
    pc = micro_cfg("cfgdp").policy
    p = ob.obs_init(jax.random.PRNGKey(0), pc, SPEC, step=True)
    ts = jnp.array([[0.0, 1.0], [300.0, 301.0]])
    emb = ob.step_features(p, ts, SPEC, "embed")
    ref = (np.asarray(ts)[..., None] / 600.0) * np.asarray(p["step"]["w"])[0] + np.asarray(p["step"]["b"])
    np.testing.assert_allclose(np.asarray(emb), ref, atol=1e-6)
    dropped = np.asarray(ob.step_features(p, ts, SPEC, "embed", jnp.array([True, False])))
    np.testing.assert_array_equal(dropped[0], np.broadcast_to(np.asarray(p["null"]), (2, 4)))
    np.testing.assert_allclose(dropped[1], ref[1], atol=1e-6)
    tok = np.asarray(ob.step_features(p, ts, SPEC, "token"))
    np.testing.assert_array_equal(tok, np.broadcast_to(np.asarray(p["token"]), (2, 2, 4)))


def test_image_downsample_is_a_box_mean_and_reaches_the_encoder():
    rng = np.random.default_rng(0)
    img = rng.uniform(-1, 1, (2, 2, 32, 32, 3)).astype(np.float32)
    # float64 reference: each output pixel the mean of its 2x2 block
    ref = np.zeros((2, 2, 16, 16, 3))
    for y in range(16):
        for x in range(16):
            ref[:, :, y, x] = img[:, :, 2 * y:2 * y + 2, 2 * x:2 * x + 2].astype(np.float64).mean(axis=(2, 3))
    np.testing.assert_allclose(np.asarray(ob.downsample(jnp.asarray(img), 2)), ref, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(ob.downsample(jnp.asarray(img), 1)), img)
    with pytest.raises(ValueError, match="not a multiple"):
        ob.downsample(jnp.zeros((1, 30, 30, 3)), 4)
    # the policy's image path: centre crop 28x28, then 2x -> the encoder sees 14x14 images whose
    # pixels are the block means of the crop; the same trained weights give other features at
    # another factor (the setting reaches the encoder)
    pc2 = micro_cfg("dp", "image_downsample=2").policy
    prep = np.asarray(ob.prepare_images(jnp.asarray(img), pc2, SPEC, None, "test"))
    assert prep.shape == (2, 2, 14, 14, 3)
    crop = img[:, :, 2:30, 2:30].astype(np.float64)
    np.testing.assert_allclose(prep, crop.reshape(2, 2, 14, 2, 14, 2, 3).mean(axis=(3, 5)), atol=1e-6)
    pc1 = micro_cfg("dp").policy
    p = ob.obs_init(jax.random.PRNGKey(0), pc1, SPEC, step=False)
    obs = {"head": jnp.asarray(img), "wrist": jnp.asarray(img), "qpos": jnp.zeros((2, 2, 7))}
    f1 = np.asarray(ob.encode_frames(p, obs, pc1, SPEC))
    f2 = np.asarray(ob.encode_frames(p, obs, pc2, SPEC))
    assert f1.shape == f2.shape and np.abs(f1 - f2).max() > 1e-3
    with pytest.raises(ConfigError, match="policy.image_downsample"):
        micro_cfg("dp", "image_downsample=3")  # 3 does not divide the 28x28 crop


# ----------------------------------------------------------------------------------------------
# Diffusion policies
# ----------------------------------------------------------------------------------------------


def test_registry_and_shapes(policies):
    with pytest.raises(ConfigError, match="policy.name"):
        get_config("tiny", ["policy.name=bogus"])
    obs = make_obs()
    for name, (pol, params) in policies.items():
        a, lam = pol.sample(params, obs, jax.random.PRNGKey(1), GUIDANCE)
        a = np.asarray(a)
        assert a.shape == (3, 8, 7) and lam.shape == (3,), name
        assert np.all(np.isfinite(a)) and np.abs(a).max() <= 1.0 + 1e-6  # clip_sample
    dp_p, cf_p = policies["dp"][1], policies["cfgdp"][1]
    assert "step" not in dp_p["obs"] and "step" in cf_p["obs"]
    assert policies["dp"][0].sample_lambda is None and policies["cfgdp-nocfg"][0].sample_lambda is None


def test_condition_dropout_rate(policies):
    b = 64
    batch = dict(make_obs(b), action=jnp.zeros((b, 8, 7)))
    for name, p_expected in (("cfgdp", 0.25), ("cfgdp-nostep", 0.25), ("cfgdp-nocfg", 0.0), ("dp", 0.0)):
        pol, params = policies[name]
        f = jax.jit(lambda k, pol=pol, params=params: pol.loss(params, batch, k)[1]["uncond_frac"])
        fracs = np.array([float(f(jax.random.PRNGKey(i))) for i in range(40)])
        # 40 x 64 Bernoulli(0.25) draws: std of the mean 0.0086; 0.04 is > 4.5 sigma
        assert abs(fracs.mean() - p_expected) < 0.04, (name, fracs.mean())
        if p_expected == 0:
            assert fracs.max() == 0


def test_cfg_lambda_one_and_zero_equal_single_branches(policies):
    obs = make_obs(3)
    key = jax.random.PRNGKey(7)
    for name in ("cfgdp", "cfgdp-nostep"):
        pol, params = policies[name]
        cond = np.asarray(pol.sample_branch(params, obs, key, True))
        unc = np.asarray(pol.sample_branch(params, obs, key, False))
        assert np.abs(cond - unc).max() > 1e-3, name  # the branches really differ
        l1 = np.asarray(pol.sample_lambda(params, obs, key, jnp.ones(3)))
        l0 = np.asarray(pol.sample_lambda(params, obs, key, jnp.zeros(3)))
        np.testing.assert_allclose(l1, cond, atol=1e-5, err_msg=name)
        np.testing.assert_allclose(l0, unc, atol=1e-5, err_msg=name)
        # per-row lambda: row 0 conditional, row 1 unconditional, from one batched call
        mixed = np.asarray(pol.sample_lambda(params, obs, key, jnp.array([1.0, 0.0, 1.0])))
        np.testing.assert_allclose(mixed[0], cond[0], atol=1e-5)
        np.testing.assert_allclose(mixed[1], unc[1], atol=1e-5)


def test_sampler_returns_the_lambda_it_used(policies):
    """sample(..., guidance) -> (chunk, lam): lam is the paper's sigmoid of the last observed
    S_t (float64 reference) for any lambda_max, S_t0, tau, and that lam is the one mixed in:
    the chunk equals sample_lambda with it. Unguided variants report 1 (nocfg) / 0 (dp)."""
    key = jax.random.PRNGKey(11)
    ts = np.array([[0, 0], [49, 50], [60, 70], [500, 599]], np.float32)
    obs = make_obs(4, timestep=ts)
    s_last = ts[:, -1].astype(np.float64)
    for name in ("cfgdp", "cfgdp-nostep"):
        pol, params = policies[name]
        for lm, s0, tau in ((1.1, 50.0, 1.0), (2.5, 65.0, 7.0), (0.4, 0.0, 100.0)):
            chunk, lam = pol.sample(params, obs, key, make_guidance(lm, s0, tau))
            ref = lm / (1.0 + np.exp(-(s_last - s0) / tau))
            np.testing.assert_allclose(np.asarray(lam), ref, rtol=1e-5, atol=1e-7, err_msg=name)
            # two separately compiled programs: equal to float32 rounding (1e-5 over a DDIM chain)
            np.testing.assert_allclose(np.asarray(chunk), np.asarray(pol.sample_lambda(params, obs, key, lam)),
                                       atol=1e-5, err_msg=name)
        chunk, lam = pol.sample(params, obs, key, make_guidance(2.5, 65.0, 7.0, "constant"))
        np.testing.assert_array_equal(np.asarray(lam), np.full(4, 2.5, np.float32))
    for name, want in (("cfgdp-nocfg", 1.0), ("dp", 0.0)):
        pol, params = policies[name]
        _, lam = pol.sample(params, obs, key, GUIDANCE)
        np.testing.assert_array_equal(np.asarray(lam), np.full(4, want, np.float32))


def test_nostep_never_reads_s_t_but_cfgdp_does(policies):
    key = jax.random.PRNGKey(3)
    obs_a = make_obs(2, timestep=np.array([[5, 6], [100, 101]], np.float32))
    obs_b = dict(obs_a, timestep=jnp.array([[400.0, 401.0], [0.0, 1.0]]))
    pol, params = policies["cfgdp-nostep"]
    lam = jnp.array([0.7, 0.7])
    np.testing.assert_array_equal(np.asarray(pol.sample_lambda(params, obs_a, key, lam)),
                                  np.asarray(pol.sample_lambda(params, obs_b, key, lam)))
    # with its schedule, S_t acts only through lambda
    chunk_a, lam_a = pol.sample(params, obs_a, key, GUIDANCE)
    np.testing.assert_allclose(np.asarray(chunk_a), np.asarray(pol.sample_lambda(params, obs_b, key, lam_a)),
                               atol=1e-5)  # two compiled programs: float32 rounding
    pol, params = policies["cfgdp"]
    ya = np.asarray(pol.sample_lambda(params, obs_a, key, lam))
    yb = np.asarray(pol.sample_lambda(params, obs_b, key, lam))
    assert np.abs(ya - yb).max() > 1e-4  # cfgdp's conditional branch does see S_t


def test_one_batch_overfits_to_near_zero_loss():
    cfg = micro_cfg("dp")
    pol = make_policy(cfg, SPEC)
    params = pol.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batch = dict(make_obs(4), action=jnp.asarray(rng.uniform(-1, 1, (4, 8, 7)), jnp.float32))
    key = jax.random.PRNGKey(5)  # fixed noise, step and crop: a memorisable target
    opt = adamw(3e-3, b1=0.9, b2=0.999, weight_decay=0.0)

    @jax.jit
    def fit(params):
        def body(carry, _):
            p, s = carry
            (l, _), g = jax.value_and_grad(pol.loss, has_aux=True)(p, batch, key)
            p, s, _ = opt.update(g, s, p)
            return (p, s), l
        (p, _), losses = jax.lax.scan(body, (params, opt.init(params)), None, length=400)
        return p, losses

    p, losses = fit(params)
    final = float(pol.loss(p, batch, key)[0])
    assert float(losses[0]) > 0.5
    assert final < 0.02 * float(losses[0]), (float(losses[0]), final)


def test_bfloat16_compute_agrees_with_float32():
    """policy.compute_dtype=bfloat16: same parameters (float32 masters), bf16 matmuls/convs. The
    loss, the gradient and a guided DDIM sample agree with float32 to bf16 precision, and the
    gradient stays float32 (the optimiser updates float32 parameters)."""
    obs = make_obs(b=4)
    batch = dict(obs, action=jnp.asarray(np.random.default_rng(5).uniform(-1, 1, (4, 8, 7)), jnp.float32))
    res = {}
    params = None
    for compute_dtype in ("float32", "bfloat16"):
        pol = make_policy(micro_cfg("cfgdp", f"policy.compute_dtype={compute_dtype}"), SPEC)
        params = pol.init(jax.random.PRNGKey(0)) if params is None else params
        loss, grads = jax.jit(jax.value_and_grad(lambda p: pol.loss(p, batch, jax.random.PRNGKey(2))[0]))(params)
        a, _ = pol.sample(params, obs, jax.random.PRNGKey(1), GUIDANCE)
        g = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(grads)])
        res[compute_dtype] = (float(loss), g, np.asarray(a), {x.dtype for x in jax.tree_util.tree_leaves(grads)})
    (l32, g32, a32, _), (l16, g16, a16, dts) = res["float32"], res["bfloat16"]
    assert dts == {np.dtype("float32")}
    assert abs(l16 - l32) <= 1e-2 * l32
    cos = g16 @ g32 / np.linalg.norm(g16) / np.linalg.norm(g32)
    assert cos > 0.999 and np.linalg.norm(g16 - g32) <= 0.05 * np.linalg.norm(g32)
    assert a16.dtype == np.float32 and np.mean(np.abs(a16 - a32)) < 0.03
    assert not np.array_equal(a16, a32)  # the bf16 path really ran in bf16
    with pytest.raises(ConfigError, match="policy.compute_dtype"):
        micro_cfg("cfgdp", "policy.compute_dtype=float16")
