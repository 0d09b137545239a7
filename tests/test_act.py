"""ACT (policies/act.py) and temporal ensembling (policies/ensembling.py), tiny sizes."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.data.synthetic import synthetic_episode
from cfgdp_jax.optim.adamw import adamw
from cfgdp_jax.policies import act as A
from cfgdp_jax.policies import ensembling
from cfgdp_jax.policies import make_policy
from cfgdp_jax.policies.base import DataSpec

IMG = 16
K = 6  # chunk length in these tests
OVERRIDES = [f"sim.image_height={IMG}", f"sim.image_width={IMG}", "policy.crop_height=0",
             "policy.crop_width=0", "policy.encoder_channels=16,16", f"policy.horizon={K}",
             "policy.action_horizon=3", "act.hidden_dim=32", "act.num_heads=4",
             "act.dim_feedforward=64", "act.enc_layers=1", "act.cvae_layers=1",
             "act.dec_layers=1", "act.latent_dim=4"]


def tiny_cfg(*extra):
    """The original layout (T_o = 1) unless `extra` says otherwise."""
    return get_config("tiny", ["policy.name=act", *OVERRIDES, "policy.obs_horizon=1", *extra])


SPEC = DataSpec(image_height=IMG, image_width=IMG)


def make_batch(b=4, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "head": jnp.asarray(rng.uniform(-1, 1, (b, 1, IMG, IMG, 3)), jnp.float32),
        "wrist": jnp.asarray(rng.uniform(-1, 1, (b, 1, IMG, IMG, 3)), jnp.float32),
        "qpos": jnp.asarray(rng.uniform(-1, 1, (b, 1, 7)), jnp.float32),
        "timestep": jnp.asarray(rng.integers(0, 100, (b, 1)), jnp.float32),
        "action": jnp.asarray(rng.uniform(-1, 1, (b, K, 7)), jnp.float32),
    }


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_cfg("act.dropout=0.0")
    policy = make_policy(cfg, SPEC)  # through the registry
    params = policy.init(jax.random.PRNGKey(0))
    return cfg, policy, params


# ----------------------------------------------------------------------------------------------
# Loss pieces
# ----------------------------------------------------------------------------------------------


def test_kl_matches_closed_form_and_monte_carlo():
    rng = np.random.default_rng(1)
    mu = rng.normal(0, 1, (3, 4))
    logvar = rng.normal(0, 0.7, (3, 4))
    got = float(A.kl_divergence(jnp.asarray(mu, jnp.float32), jnp.asarray(logvar, jnp.float32)))
    var = np.exp(logvar)
    closed = np.mean(np.sum(0.5 * (var + mu ** 2 - 1.0 - logvar), axis=1))
    assert abs(got - closed) < 1e-5 * max(1.0, abs(closed))
    # Monte Carlo: E_q[log q(z) - log p(z)] per row, summed over dims, mean over rows
    n = 200_000
    z = mu[None] + np.sqrt(var)[None] * rng.normal(size=(n,) + mu.shape)
    log_q = -0.5 * (np.log(2 * np.pi) + logvar[None] + (z - mu[None]) ** 2 / var[None])
    log_p = -0.5 * (np.log(2 * np.pi) + z ** 2)
    mc = np.mean(np.sum(log_q - log_p, axis=2))
    assert abs(mc - closed) < 0.03 * max(1.0, abs(closed))
    # zero exactly at the prior
    assert float(A.kl_divergence(jnp.zeros((2, 4)), jnp.zeros((2, 4)))) == 0.0


def test_masked_l1_matches_numpy():
    rng = np.random.default_rng(2)
    p, t = rng.normal(size=(3, K, 7)), rng.normal(size=(3, K, 7))
    pad = np.zeros((3, K), bool)
    pad[1, 4:] = True
    pad[2, 2:] = True
    got = float(A.masked_l1(jnp.asarray(p), jnp.asarray(t), jnp.asarray(pad)))
    want = np.abs(p - t)[~pad].mean()
    assert abs(got - want) < 1e-5
    assert abs(float(A.masked_l1(jnp.asarray(p), jnp.asarray(t))) - np.abs(p - t).mean()) < 1e-5


# ----------------------------------------------------------------------------------------------
# The model
# ----------------------------------------------------------------------------------------------


def test_policy_shapes_and_contract(setup):
    cfg, policy, params = setup
    assert policy.name == "act" and policy.obs_horizon == 1 and policy.horizon == K
    assert policy.execution == "temporal_ensemble"
    batch = make_batch()
    obs = {k: v for k, v in batch.items() if k != "action"}
    a1, lam = policy.sample(params, obs, jax.random.PRNGKey(1), None)
    a2, _ = policy.sample(params, obs, jax.random.PRNGKey(2), None)
    assert a1.shape == (4, K, 7)
    np.testing.assert_array_equal(np.asarray(lam), np.zeros(4))  # ACT is unguided: lambda 0
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))  # z = 0: deterministic
    # sample is decode at z = 0
    imgs = A.window_images(obs, cfg.policy, SPEC, None)
    assert imgs.shape == (4, 1, 2, IMG, IMG, 3)
    np.testing.assert_array_equal(np.asarray(A.window_state(obs, cfg.policy)), np.asarray(obs["qpos"][:, -1]))
    dz = A.decode(params, imgs, obs["qpos"][:, -1], jnp.zeros((4, cfg.act.latent_dim)), cfg.act)
    np.testing.assert_allclose(np.asarray(dz), np.asarray(a1), atol=1e-6)
    # z matters to the decoder (the CVAE is wired in)
    d1 = A.decode(params, imgs, obs["qpos"][:, -1], jnp.ones((4, cfg.act.latent_dim)), cfg.act)
    assert np.abs(np.asarray(d1) - np.asarray(dz)).max() > 1e-4
    loss, m = policy.loss(params, batch, jax.random.PRNGKey(3))
    assert np.isfinite(float(loss))
    assert abs(float(loss) - (float(m["l1"]) + cfg.act.kl_weight * float(m["kl"]))) < 1e-4
    # only the current (last) frame is used: an older frame in the window changes nothing
    b2 = {k: (jnp.concatenate([v[:, :1] * 0 + 0.5, v], axis=1) if k != "action" else v)
          for k, v in batch.items()}
    obs2 = {k: v for k, v in b2.items() if k != "action"}
    np.testing.assert_allclose(np.asarray(policy.sample(params, obs2, None, None)[0]), np.asarray(a1),
                               atol=1e-6)


def test_eval_loss_is_the_loss_without_dropout_or_noise(setup):
    """The validation's eval-mode loss: centre crop, the posterior mean as z, no dropout, so it
    is the same number with any dropout rate and any key; the training loss is not."""
    cfg, policy, params = setup
    batch = make_batch(seed=5)
    drop = make_policy(tiny_cfg("act.dropout=0.5"), SPEC)  # the same parameter shapes
    ev = float(policy.eval_loss(params, batch))
    assert float(drop.eval_loss(params, batch)) == pytest.approx(ev, rel=1e-6)
    # by hand from the pieces, in evaluation mode
    obs = {k: v for k, v in batch.items() if k != "action"}
    imgs = A.window_images(obs, cfg.policy, SPEC, None)
    mu, logvar = A.posterior(params, batch["qpos"][:, -1], batch["action"], cfg.act, None, None)
    pred = A.decode(params, imgs, A.window_state(obs, cfg.policy), mu, cfg.act)
    ref = float(A.masked_l1(pred, batch["action"], None)) + cfg.act.kl_weight * float(A.kl_divergence(mu, logvar))
    assert ev == pytest.approx(ref, rel=1e-5)
    t1 = float(drop.loss(params, batch, jax.random.PRNGKey(1))[0])
    t2 = float(drop.loss(params, batch, jax.random.PRNGKey(2))[0])
    assert t1 != t2 and abs(t1 - ev) > 1e-4  # masks and noise move the training-mode loss


def test_posterior_ignores_padded_steps(setup):
    cfg, _, params = setup
    batch = make_batch(seed=3)
    q, a = batch["qpos"][:, -1], batch["action"]
    pad = np.zeros((4, K), bool)
    pad[:, 4:] = True
    mu, lv = A.posterior(params, q, a, cfg.act, jnp.asarray(pad))
    a2 = np.asarray(a).copy()
    a2[:, 4:] = 7.0
    mu2, lv2 = A.posterior(params, q, jnp.asarray(a2), cfg.act, jnp.asarray(pad))
    np.testing.assert_allclose(np.asarray(mu2), np.asarray(mu), atol=1e-5)
    np.testing.assert_allclose(np.asarray(lv2), np.asarray(lv), atol=1e-5)
    mu3, _ = A.posterior(params, q, jnp.asarray(a2), cfg.act, None)
    assert np.abs(np.asarray(mu3) - np.asarray(mu)).max() > 1e-4


@pytest.fixture(scope="module")
def overfit(setup):
    """400 AdamW steps on one batch of 4 (one compiled step); the first step's gradients."""
    _, policy, params = setup
    batch = make_batch(b=4, seed=5)
    opt = adamw(1e-3, weight_decay=0.0)

    @jax.jit
    def step(p, s, k):
        (_, m), g = jax.value_and_grad(policy.loss, has_aux=True)(p, batch, k)
        p, s, _ = opt.update(g, s, p)
        return p, s, m["l1"], g

    p, s = params, opt.init(params)
    l1s, first_grads = [], None
    for i, k in enumerate(jax.random.split(jax.random.PRNGKey(6), 400)):
        p, s, l1, g = step(p, s, k)
        l1s.append(float(l1))
        if i == 0:
            first_grads = g
    return batch, p, np.asarray(l1s), first_grads


def test_gradients_reach_every_part(overfit):
    grads = overfit[3]
    for part in ("backbone", "input_proj", "qpos_proj", "latent_out_proj", "query_embed",
                 "encoder", "decoder", "action_head", "cvae"):
        g = max(float(jnp.abs(x).max()) for x in jax.tree_util.tree_leaves(grads[part]))
        assert g > 0.0, part


def test_feature_map_shape_and_obs_horizon_check():
    cfg = get_config("cpu", ["policy.name=act"])
    assert cfg.policy.obs_horizon == get_config("cpu").policy.obs_horizon == 2  # DP's window
    assert (cfg.train.batch_size, cfg.train.num_steps) == (32, 8000)  # the act preset
    assert get_config("cpu").train.num_steps == 24000  # other policies keep the preset
    user = get_config("cpu", ["policy.name=act", "train.num_steps=7", "batch_size=5"])
    assert (user.train.num_steps, user.train.batch_size) == (7, 5)  # the user's overrides win
    assert get_config("paper", ["policy.name=act"]).train.lr == 1e-5
    h, w, c = A.feature_map_shape(cfg.policy, DataSpec(64, 64))
    # cpu: the 56 px crop downsampled to 28 px, three stride-2 convs -> 4; long: 56 px -> 7
    assert (h, w, c) == (4, 4, cfg.policy.encoder_channels[-1])
    long = get_config("long", ["policy.name=act"]).policy
    assert A.feature_map_shape(long, DataSpec(64, 64)) == (7, 7, long.encoder_channels[-1])
    assert get_config("cpu", ["policy.name=act", "policy.obs_horizon=1"]).policy.obs_horizon == 1  # the original
    # docs/act.md, "Variants": DP's number of training samples, the paper's width on cpu images
    dp = get_config("cpu", ["policy.name=dp"]).train
    same = get_config("cpu", ["policy.name=act", "train.num_steps=24000"]).train
    assert same.num_steps * same.batch_size == dp.num_steps * dp.batch_size == 768_000
    wide = get_config("cpu", ["policy.name=act", "act.hidden_dim=512", "act.num_heads=8",
                              "act.dim_feedforward=3200", "act.enc_layers=4", "act.cvae_layers=4"])
    assert wide.act == get_config("paper", ["policy.name=act"]).act
    assert wide.sim.image_height == 64 and wide.policy.encoder == "small_cnn"
    with pytest.raises(ConfigError, match="policy.obs_horizon"):
        A.make_act_policy(get_config("cpu", ["policy.name=act", "policy.obs_horizon=16",
                                             "policy.action_horizon=1"]), DataSpec(64, 64))
    with pytest.raises(ConfigError, match="act.hidden_dim"):
        get_config("cpu", ["policy.name=act", "act.num_heads=5"])


def test_overfits_one_batch(setup, overfit):
    _, policy, _ = setup
    batch, p, l1s, _ = overfit
    obs = {k: v for k, v in batch.items() if k != "action"}
    l1_test = float(jnp.mean(jnp.abs(policy.sample(p, obs, None, None)[0] - batch["action"])))
    assert l1s[0] > 0.3  # random targets in [-1, 1]: the untrained error is large
    assert l1_test < 0.05, (l1s[0], l1s[-1], l1_test)


# ----------------------------------------------------------------------------------------------
# T_o = 2: the previous frame's images and joint state
# ----------------------------------------------------------------------------------------------


def test_state_vector_is_current_qpos_then_its_changes():
    rng = np.random.default_rng(7)
    q = rng.normal(size=(3, 3, 7))
    got = np.asarray(A.state_vector(jnp.asarray(q, jnp.float32)))
    want = np.concatenate([q[:, 2], q[:, 2] - q[:, 1], q[:, 1] - q[:, 0]], axis=1)
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(np.asarray(A.state_vector(jnp.asarray(q[:, :1], jnp.float32))), q[:, 0],
                               atol=1e-7)


def two_frame_obs(seed=0):
    b = make_batch(seed=seed)
    rng = np.random.default_rng(seed + 100)
    return {"head": jnp.concatenate([jnp.asarray(rng.uniform(-1, 1, (4, 1, IMG, IMG, 3)), jnp.float32), b["head"]], 1),
            "wrist": jnp.concatenate([jnp.asarray(rng.uniform(-1, 1, (4, 1, IMG, IMG, 3)), jnp.float32), b["wrist"]], 1),
            "qpos": jnp.concatenate([jnp.asarray(rng.uniform(-1, 1, (4, 1, 7)), jnp.float32), b["qpos"]], 1),
            "timestep": jnp.concatenate([b["timestep"] - 1, b["timestep"]], 1)}


def test_two_frame_act_sees_the_previous_frame_and_one_frame_act_does_not(setup):
    cfg1, pol1, params1 = setup
    cfg2 = tiny_cfg("act.dropout=0.0", "policy.obs_horizon=2")
    pol2 = make_policy(cfg2, SPEC)
    params2 = pol2.init(jax.random.PRNGKey(0))
    assert pol2.obs_horizon == 2
    assert params2["frame_embed"]["embedding"].shape == (2, 32) and "frame_embed" not in params1
    assert params2["qpos_proj"]["w"].shape[0] == 14 and params1["qpos_proj"]["w"].shape[0] == 7
    obs = two_frame_obs()
    s1 = jax.jit(lambda o: pol1.sample(params1, o, None, None)[0])  # one compile each
    s2 = jax.jit(lambda o: pol2.sample(params2, o, None, None)[0])
    base2, base1 = np.asarray(s2(obs)), np.asarray(s1(obs))
    for field in ("head", "wrist", "qpos"):  # only the previous frame (index 0) changes
        o = dict(obs)
        o[field] = obs[field].at[:, 0].add(0.5)
        assert np.abs(np.asarray(s2(o)) - base2).max() > 1e-4, field
        assert np.abs(np.asarray(s1(o)) - base1).max() == 0.0, field
    # swapping the two frames' images changes the output (the frame embedding tells them apart)
    o = dict(obs)
    for cam in ("head", "wrist"):
        o[cam] = obs[cam][:, ::-1]
    assert np.abs(np.asarray(s2(o)) - base2).max() > 1e-4
    # one frame is not enough for a two-frame policy
    with pytest.raises(ValueError, match="policy.obs_horizon=2"):
        pol2.sample(params2, {k: v[:, -1:] for k, v in obs.items()}, None, None)
    loss, m = pol2.loss(params2, {**obs, "action": make_batch()["action"]}, jax.random.PRNGKey(3))
    assert np.isfinite(float(loss))


def test_two_frame_windows_at_an_episode_start_repeat_frame_zero():
    from cfgdp_jax.data.dataset import dataset_from_episodes
    from cfgdp_jax.data.windows import build_window_index, gather_windows

    cfg = tiny_cfg("policy.obs_horizon=2")
    pc = cfg.policy
    eps = [synthetic_episode(12, IMG, IMG, seed=s, split="train", pattern="square") for s in range(2)]
    ds = dataset_from_episodes(eps)
    # as training/train.py builds them: pad_before = T_o - 1, pad_after = T_a - 1
    idx = build_window_index(ds.episode_ends, ds.split == "train", horizon=pc.horizon,
                             pad_before=pc.obs_horizon - 1, pad_after=pc.action_horizon - 1)
    data = {k: jnp.asarray(getattr(ds, k)) for k in ("head", "wrist", "qpos", "action", "timestep")}
    w = jax.tree_util.tree_map(np.asarray, gather_windows(data, jnp.asarray(idx), obs_horizon=2, horizon=K))
    for e, start in enumerate((0, 12)):
        first = int(np.flatnonzero(idx[:, 0] == start)[0])  # the episode's first window
        assert idx[first, 2] == start - 1  # starts one frame before the episode
        for f in ("head", "wrist", "qpos"):  # both observed frames are frame 0
            np.testing.assert_array_equal(w[f][first, 0], getattr(ds, f)[start])
            np.testing.assert_array_equal(w[f][first, 1], getattr(ds, f)[start])
        np.testing.assert_array_equal(w["timestep"][first], [0, 0])
        # actions: frame 0's (the padded previous frame), frame 0's (current), then 1, 2, ...
        np.testing.assert_array_equal(w["action"][first], ds.action[[start, start] + list(range(start + 1, start + K - 1))])
        # the next window: frames 0 and 1, actions from frame 0 on
        np.testing.assert_array_equal(w["qpos"][first + 1], ds.qpos[[start, start + 1]])
        np.testing.assert_array_equal(w["action"][first + 1], ds.action[start:start + K])
    assert not np.array_equal(ds.qpos[0], ds.qpos[1])  # the frames do differ


# ----------------------------------------------------------------------------------------------
# Temporal ensembling
# ----------------------------------------------------------------------------------------------

H3 = 3


def hand_chunks(n):
    """Chunk predicted at step t: its entry j (for step t + j) is 10 t + j. [n, H3, 1]."""
    return np.array([[[10.0 * t + j] for j in range(H3)] for t in range(n)], np.float32)


@pytest.mark.parametrize("k", [0.01, 1.0])
def test_ensemble_on_hand_made_chunks(k):
    chunks = hand_chunks(5)
    e = lambda i: math.exp(-k * i)  # noqa: E731
    # predictions for step t, oldest first: chunk t' = t-2 .. t gives 10 t' + (t - t')
    expected = [
        0.0,
        (1 * e(0) + 10 * e(1)) / (e(0) + e(1)),
        (2 * e(0) + 11 * e(1) + 20 * e(2)) / (e(0) + e(1) + e(2)),
        (12 * e(0) + 21 * e(1) + 30 * e(2)) / (e(0) + e(1) + e(2)),
        (22 * e(0) + 31 * e(1) + 40 * e(2)) / (e(0) + e(1) + e(2)),
    ]
    step = jax.jit(lambda s, c: ensembling.step(s, c, k=k))
    s = ensembling.init(H3, 1)
    got = []
    for t in range(5):
        s, a = step(s, jnp.asarray(chunks[t]))
        got.append(float(a[0]))
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    # vmapped over two environments and scanned over time: same numbers, second env offset
    both = jnp.asarray(np.stack([chunks, chunks + 100.0], axis=1))  # [T, 2, H3, 1]
    s0 = jax.vmap(lambda _: ensembling.init(H3, 1))(jnp.arange(2))

    def body(st, c):
        st, a = jax.vmap(lambda x, y: ensembling.step(x, y, k=k))(st, c)
        return st, a

    _, acts = jax.jit(lambda s0, cs: jax.lax.scan(body, s0, cs))(s0, both)
    np.testing.assert_allclose(np.asarray(acts)[:, 0, 0], expected, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(acts)[:, 1, 0], np.array(expected) + 100.0, rtol=1e-5)


def test_ensembled_action_for_k_half_against_hand_computed_means():
    # horizon 4, k = 0.5; the chunk predicted at step t' holds 10 t' + j + 1 for step t' + j.
    # Weights oldest first: exp(0), exp(-0.5), exp(-1), exp(-1.5)
    w = [1.0, 0.6065306597126334, 0.36787944117144233, 0.22313016014842982]
    # step 0: chunk0[0] = 1; step 1: chunk0[1] = 2, chunk1[0] = 11; step 2: 3, 12, 21;
    # step 3: 4, 13, 22, 31 (= 12.23881160384322 by hand: 26.8953... / 2.19754...)
    expected = [1.0,
                (2 * w[0] + 11 * w[1]) / (w[0] + w[1]),  # 5.397866019183309
                (3 * w[0] + 12 * w[1] + 21 * w[2]) / (w[0] + w[1] + w[2]),  # 9.118589989531742
                12.23881160384322]
    np.testing.assert_allclose(expected[1:3], [5.397866019183309, 9.118589989531742], rtol=1e-12)
    s = ensembling.init(4, 1)
    got = []
    for t in range(4):
        chunk = jnp.asarray([[10.0 * t + j + 1] for j in range(4)], jnp.float32)
        s = ensembling.add_chunk(s, chunk)
        got.append(float(ensembling.ensembled_action(s, k=0.5)[0]))
        s = s._replace(t=s.t + 1)
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def full_buffer_weights(horizon, k):
    """The normalised weights of the `horizon` predictions for step horizon - 1, oldest first:
    chunk t' predicts the one-hot e_t' for every step, so the ensembled action IS the weights."""
    chunks = jnp.broadcast_to(jnp.eye(horizon)[:, None, :], (horizon, horizon, horizon))  # [t', j, A]
    _, acts = jax.lax.scan(lambda s, c: ensembling.step(s, c, k=k), ensembling.init(horizon, horizon), chunks)
    return np.asarray(acts[-1], np.float64)


def test_span_k_makes_the_weights_span_the_chunk_as_the_originals():
    assert ensembling.span_k(16) == 0.0625 and ensembling.span_k(100) == 0.01
    with pytest.raises(ValueError, match="chunk"):
        ensembling.span_k(0)
    # the original: k = 0.01 over 100 steps, newest / oldest = exp(-0.99) = 0.3716
    w100 = full_buffer_weights(100, 0.01)
    assert abs(w100.sum() - 1.0) < 1e-5
    np.testing.assert_allclose(w100[-1] / w100[0], 0.3715766910220457, rtol=1e-5)
    # ours: k = 1/16 over the 16-step chunk, newest / oldest = exp(-15/16) = 0.3916, and the
    # decay over one chunk length exp(-16 k) = e^-1 exactly as the original's exp(-100 x 0.01)
    w16 = full_buffer_weights(16, ensembling.span_k(16))
    np.testing.assert_allclose(w16[-1] / w16[0], 0.391605626676799, rtol=1e-5)
    np.testing.assert_allclose(w16[1:] / w16[:-1], np.full(15, 0.9394130628134758), rtol=1e-5)
    assert math.exp(-16 * ensembling.span_k(16)) == math.exp(-1.0)
    # the original's k on our chunk barely decays: exp(-0.15) = 0.8607
    w = full_buffer_weights(16, 0.01)
    np.testing.assert_allclose(w[-1] / w[0], 0.8607079764250578, rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# Through the generic machinery: train_run (train, validate, checkpoint) and the api runner
# ----------------------------------------------------------------------------------------------


def test_trains_and_runs_through_generic_loop_and_api(act_runs, sim_dataset):
    """The session's T_o = 1 ACT (tests/conftest.py: 4 steps of train_run, validation and a
    checkpoint every 2) and the api runner's temporal ensembling by hand."""
    import json

    from cfgdp_jax.policies import api
    from cfgdp_jax.policies import normalizer as nz

    run, ds = act_runs[1], sim_dataset
    assert (run / "checkpoints" / "ckpt_00000004.npz").exists()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "val_loss" in r] == [2, 4]
    assert all(np.isfinite(r["val_loss"]) for r in rows if "val_loss" in r)
    # beside the training-mode loss, the eval-mode one (no dropout, z = mu)
    assert [r["step"] for r in rows if "val_loss_eval" in r] == [2, 4]
    assert all(np.isfinite(r["val_loss_eval"]) and r["val_loss_eval"] != r["val_loss"]
               for r in rows if "val_loss" in r)
    saved = json.loads((run / "config.json").read_text())
    assert saved["policy"]["name"] == "act" and saved["policy"]["obs_horizon"] == 1

    loaded = api.load_run(run)
    assert loaded.step == 4 and loaded.policy.execution == "temporal_ensemble"
    runner = api.load_policy(run)
    runner.reset()
    obs = [{"head": ds.head[i], "wrist": ds.wrist[i], "qpos": ds.qpos[i], "timestep": i}
           for i in range(3)]
    acts = [runner.act(o) for o in obs]
    assert all(a.shape == (1, 7) for a in acts)
    # by hand: chunks c_t in joint units; step 2 mixes c0[2], c1[1], c2[0] (oldest heaviest)
    chunks = []
    for o in obs:
        w = {k: np.asarray(v)[None, None] for k, v in o.items()}
        c, _ = loaded.policy.sample(loaded.params, nz.normalize_batch(loaded.normalizer, w), None,
                                    loaded.guidance)
        chunks.append(np.asarray(nz.unnormalize_action(loaded.normalizer, c))[0])
    # ACT's weights exp(-k i), i = 0 for the oldest prediction, normalised
    w = np.exp(-loaded.cfg.act.ensemble_k * np.arange(3.0))
    w = w / w.sum()
    want = w[0] * chunks[0][2] + w[1] * chunks[1][1] + w[2] * chunks[2][0]
    np.testing.assert_allclose(acts[2][0], want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(acts[0][0], chunks[0][0], rtol=1e-4, atol=1e-5)
    runner.reset()  # a reset empties the buffer: the first action is again c0[0]
    np.testing.assert_allclose(runner.act(obs[0])[0], chunks[0][0], rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def two_frame_run(act_runs, sim_dataset):
    """The session's T_o = 2 ACT (tests/conftest.py) and five raw frames of its data."""
    ds = sim_dataset
    obs = [{"head": ds.head[i], "wrist": ds.wrist[i], "qpos": ds.qpos[i], "timestep": i} for i in range(5)]
    return act_runs[2], obs


def chunk_of(loaded, frames):
    """The policy's chunk [K, 7] in joint units for a window of raw observations (oldest first)."""
    from cfgdp_jax.policies import normalizer as nz

    w = {k: np.stack([np.asarray(o[k]) for o in frames])[None] for k in frames[0]}
    c, _ = loaded.policy.sample(loaded.params, nz.normalize_batch(loaded.normalizer, w), None, loaded.guidance)
    return np.asarray(nz.unnormalize_action(loaded.normalizer, c))[0]


def test_two_frame_act_trains_and_runs_chunked_and_ensembled_through_the_api(two_frame_run):
    from cfgdp_jax.policies import api

    run, obs = two_frame_run
    loaded = api.load_run(run)
    assert loaded.step == 4 and loaded.policy.obs_horizon == 2 and loaded.cfg.policy.obs_horizon == 2
    # chunked execution (act.temporal_ensemble=false): T_a actions per call from chunk[T_o - 1:]
    chunked = api.with_overrides(loaded, ["act.temporal_ensemble=false"])
    assert chunked.policy.execution == "chunk"
    ta = chunked.policy.action_horizon
    assert len(obs) == ta + 1
    runner = api.PolicyRunner(chunked)
    runner.reset()
    a0 = runner.act(obs[0])
    assert a0.shape == (ta, 7)
    np.testing.assert_allclose(a0, chunk_of(chunked, [obs[0], obs[0]])[1:1 + ta], rtol=1e-4, atol=1e-5)
    for o in obs[1:ta]:  # the frames the open-loop steps produce
        runner.observe(o)
    a_next = runner.act(obs[ta])  # window: frames T_a - 1 and T_a
    np.testing.assert_allclose(a_next, chunk_of(chunked, [obs[ta - 1], obs[ta]])[1:1 + ta], rtol=1e-4, atol=1e-5)
    assert not np.allclose(a_next, a0)
    # temporal ensembling with k = 1/16: the chunks from the current frame on (chunk[1:])
    ens = api.with_overrides(loaded, [f"act.ensemble_k={ensembling.span_k(16)}"])
    assert ens.cfg.act.ensemble_k == 0.0625 and ens.policy.execution == "temporal_ensemble"
    runner = api.PolicyRunner(ens)
    runner.reset()
    acts = [runner.act(o) for o in obs[:3]]
    assert all(a.shape == (1, 7) for a in acts)
    c0 = chunk_of(ens, [obs[0], obs[0]])
    c1 = chunk_of(ens, [obs[0], obs[1]])
    c2 = chunk_of(ens, [obs[1], obs[2]])
    np.testing.assert_allclose(acts[0][0], c0[1], rtol=1e-4, atol=1e-5)
    w = np.array([1.0, math.exp(-0.0625), math.exp(-0.125)])
    want = (w[0] * c0[3] + w[1] * c1[2] + w[2] * c2[1]) / w.sum()
    np.testing.assert_allclose(acts[2][0], want, rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# Beyond the original: S_t as an input token (act.step_token), z drawn from the prior (act.z_mode)
# ----------------------------------------------------------------------------------------------


def test_step_token_reads_s_t_and_without_it_s_t_is_ignored(setup):
    cfg0, pol0, params0 = setup
    cfg1 = tiny_cfg("act.dropout=0.0", "act.step_token=true")
    pol1 = make_policy(cfg1, SPEC)
    params1 = pol1.init(jax.random.PRNGKey(0))
    assert params1["step_proj"]["w"].shape == (1, 32) and params1["step_pos"]["embedding"].shape == (1, 32)
    assert "step_proj" not in params0 and "step_pos" not in params0
    # the token's parameters are drawn after the others: the rest are the run without it
    for k in params0:
        for a, b in zip(jax.tree_util.tree_leaves(params0[k]), jax.tree_util.tree_leaves(params1[k])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    obs = {k: v for k, v in make_batch().items() if k != "action"}
    later = dict(obs, timestep=obs["timestep"] + 40.0)
    s0 = jax.jit(lambda o: pol0.sample(params0, o, None, None)[0])
    s1 = jax.jit(lambda o: pol1.sample(params1, o, None, None)[0])
    assert np.abs(np.asarray(s1(later)) - np.asarray(s1(obs))).max() > 1e-4  # S_t changes the chunk
    assert np.abs(np.asarray(s0(later)) - np.asarray(s0(obs))).max() == 0.0  # off: S_t is not read
    # only S_t of the current frame is the token's input
    two = tiny_cfg("act.dropout=0.0", "act.step_token=true", "policy.obs_horizon=2")
    pol2 = make_policy(two, SPEC)
    p2 = pol2.init(jax.random.PRNGKey(0))
    o2 = two_frame_obs()
    base = np.asarray(pol2.sample(p2, o2, None, None)[0])
    assert np.abs(np.asarray(pol2.sample(p2, dict(o2, timestep=o2["timestep"].at[:, 0].add(40.0)), None, None)[0])
                  - base).max() == 0.0
    assert np.abs(np.asarray(pol2.sample(p2, dict(o2, timestep=o2["timestep"].at[:, 1].add(40.0)), None, None)[0])
                  - base).max() > 1e-4
    # it trains: the loss reads S_t and its gradient reaches the token
    batch = make_batch()
    g = jax.grad(lambda p: pol1.loss(p, batch, jax.random.PRNGKey(1))[0])(params1)
    assert float(jnp.abs(g["step_proj"]["w"]).max()) > 0 and float(jnp.abs(g["step_pos"]["embedding"]).max()) > 0


def test_z_from_the_prior_is_stochastic_and_z_zero_is_deterministic(setup):
    cfg0, pol0, params0 = setup
    with pytest.raises(ConfigError, match="act.z_mode"):
        tiny_cfg("act.z_mode=normal")
    polp = make_policy(tiny_cfg("act.dropout=0.0", "act.z_mode=prior"), SPEC)
    obs = {k: v for k, v in make_batch().items() if k != "action"}
    k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
    z0 = [np.asarray(pol0.sample(params0, obs, k, None)[0]) for k in (k1, k2)]
    zp = [np.asarray(polp.sample(params0, obs, k, None)[0]) for k in (k1, k1, k2)]  # the same parameters
    np.testing.assert_array_equal(z0[0], z0[1])  # z = 0: the key plays no part
    np.testing.assert_array_equal(zp[0], zp[1])  # the same key, the same draw
    assert np.abs(zp[0] - zp[2]).max() > 1e-4  # another key, another chunk
    assert np.abs(zp[0] - z0[0]).max() > 1e-4  # not the z = 0 chunk
    # one draw per row: identical observations in two rows get different chunks
    same = {k: jnp.repeat(v[:1], 2, axis=0) for k, v in obs.items()}
    c = np.asarray(polp.sample(params0, same, k1, None)[0])
    assert np.abs(c[0] - c[1]).max() > 1e-4
    with pytest.raises(ValueError, match="z_mode=prior"):
        polp.sample(params0, obs, None, None)


def test_z_mode_is_an_inference_setting_of_a_trained_act_and_the_step_token_is_not(act_runs):
    from cfgdp_jax.policies import api

    run = api.load_run(act_runs[2])
    assert run.cfg.act.z_mode == "zero" and not run.cfg.act.step_token
    prior = api.with_overrides(run, ["act.z_mode=prior"])
    T_o, H, W = run.policy.obs_horizon, run.cfg.sim.image_height, run.cfg.sim.image_width
    rng = np.random.default_rng(0)
    w = {"head": rng.integers(0, 255, (3, T_o, H, W, 3), dtype=np.uint8),
         "wrist": rng.integers(0, 255, (3, T_o, H, W, 3), dtype=np.uint8),
         "qpos": np.zeros((3, T_o, 7), np.float32),
         "timestep": np.zeros((3, T_o), np.float32)}
    acts = {name: [np.asarray(api.make_batched_act(r)(r.params, w, jax.random.PRNGKey(s), r.guidance)[0])
                   for s in (0, 1)] for name, r in (("zero", run), ("prior", prior))}
    np.testing.assert_array_equal(acts["zero"][0], acts["zero"][1])
    assert np.abs(acts["prior"][0] - acts["prior"][1]).max() > 0
    with pytest.raises(ConfigError, match="act.step_token: a training setting"):
        api.with_overrides(run, ["act.step_token=true"])
