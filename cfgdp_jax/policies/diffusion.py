"""Diffusion Policy and the CFG-DP family: dp, cfgdp, cfgdp-nocfg, cfgdp-nostep.

All four share the observation pipeline (observation.py), the conditional 1-D U-Net with FiLM
(nn/unet1d.py), DDPM training with epsilon prediction (`num_train_timesteps` = 100,
`squaredcos_cap_v2`) and DDIM sampling (10 steps). They differ only in the step features that
are appended to every frame of the global condition and in how the sampler mixes branches:

| variant       | training step features                     | sampling                                  |
| ------------- | ------------------------------------------ | ----------------------------------------- |
| dp            | none                                       | one branch                                |
| cfgdp         | embed(S_t), null with prob. p_uncond       | eps* = lam eps(embed) + (1-lam) eps(null) |
| cfgdp-nocfg   | embed(S_t), never dropped                  | one branch, embed(S_t) (lambda = 1)       |
| cfgdp-nostep  | token, null with prob. p_uncond            | eps* = lam eps(token) + (1-lam) eps(null) |

lam = lambda_max * sigmoid((S_t - S_t0) / tau) with S_t the last observed frame's count (paper
eq. 2 with tau = 1), or lambda_max with lambda_mode = constant: the Guidance passed to
`sample` (diffusion/guidance.py), whose lam comes back with the chunk. For the CFG variants both
branches go through the U-Net as ONE batched call per denoising step ([2B] rows), and the
image encoders run once per sample call, not once per denoising step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cfgdp_jax.config import Config
from cfgdp_jax.diffusion.guidance import Guidance, cfg_mix, guidance_lambda
from cfgdp_jax.diffusion.samplers import sample as diffusion_sample
from cfgdp_jax.diffusion.schedule import add_noise, make_schedule
from cfgdp_jax.nn.unet1d import unet1d_apply, unet1d_cond_cache, unet1d_init
from cfgdp_jax.policies import observation
from cfgdp_jax.policies.base import DataSpec, Policy

_USES_STEP = {"dp": False, "cfgdp": True, "cfgdp-nocfg": True, "cfgdp-nostep": True}
_COND_SOURCE = {"cfgdp": "embed", "cfgdp-nocfg": "embed", "cfgdp-nostep": "token"}
_IS_CFG = {"dp": False, "cfgdp": True, "cfgdp-nocfg": False, "cfgdp-nostep": True}


def global_cond_dim(cfg: Config, spec: DataSpec) -> int:
    p = cfg.policy
    e = p.step_embed_dim if _USES_STEP[p.name] else 0
    return p.obs_horizon * (observation.frame_dim(p, spec) + e)


def make_diffusion_policy(cfg: Config, spec: DataSpec) -> Policy:
    """The Policy for cfg.policy.name, one of dp, cfgdp, cfgdp-nocfg, cfgdp-nostep (see the
    module docstring)."""
    pc = cfg.policy
    name = pc.name
    if name not in _USES_STEP:
        raise ValueError(f"make_diffusion_policy: {name!r} is not one of {tuple(_USES_STEP)}")
    uses_step, is_cfg = _USES_STEP[name], _IS_CFG[name]
    cond_source = _COND_SOURCE.get(name)
    p_uncond = pc.p_uncond if is_cfg else 0.0
    sched = make_schedule(pc.num_train_timesteps, pc.beta_schedule)
    gdim = global_cond_dim(cfg, spec)
    a_dim = spec.action_dim

    def init(key):
        k_obs, k_net = jax.random.split(key)
        return {
            "obs": observation.obs_init(k_obs, pc, spec, step=uses_step),
            "unet": unet1d_init(k_net, a_dim, gdim, down_dims=pc.down_dims,
                                kernel_size=pc.kernel_size, n_groups=pc.n_groups,
                                step_embed_dim=pc.diffusion_step_embed_dim,
                                cond_predict_scale=pc.cond_predict_scale),
        }

    compute_dtype = observation.compute_dtype(pc)

    def eps_net(params, x, k, gc):
        # matmuls / convs in policy.compute_dtype; the epsilon estimate is float32
        return unet1d_apply(params["unet"], x.astype(compute_dtype), k, gc.astype(compute_dtype),
                            n_groups=pc.n_groups).astype(jnp.float32)

    def eps_fn_of(params, gc):
        """The sampler's eps(x, k) for global condition gc: the condition's share of every FiLM
        projection is computed here once per sample call, not at each denoising step
        (nn/unet1d.unet1d_cond_cache; equal up to summation order)."""
        cache = unet1d_cond_cache(params["unet"], gc.astype(compute_dtype))
        return lambda x, k: unet1d_apply(params["unet"], x.astype(compute_dtype), k, None, n_groups=pc.n_groups,
                                         cond_cache=cache).astype(jnp.float32)

    def loss(params, batch, key):
        """Epsilon-prediction MSE; batch normalised (base.py). Returns (loss, metrics)."""
        k_crop, k_drop, k_noise, k_step = jax.random.split(key, 4)
        b = batch["action"].shape[0]
        frames = observation.encode_frames(params["obs"], batch, pc, spec, key=k_crop)
        drop = jax.random.bernoulli(k_drop, p_uncond, (b,)) if is_cfg else jnp.zeros((b,), bool)
        if uses_step:
            feats = observation.step_features(params["obs"], batch["timestep"], spec, cond_source,
                                     drop if is_cfg else None)
            gc = observation.global_cond(frames, feats)
        else:
            gc = observation.global_cond(frames)
        x0 = batch["action"].astype(jnp.float32)
        noise = jax.random.normal(k_noise, x0.shape, jnp.float32)
        k = jax.random.randint(k_step, (b,), 0, pc.num_train_timesteps)
        pred = eps_net(params, add_noise(sched, x0, noise, k), k, gc)
        mse = jnp.mean(jnp.square(pred - noise))
        return mse, {"loss": mse, "uncond_frac": jnp.mean(drop.astype(jnp.float32))}

    def _conds(params, obs):
        """(cond gc, uncond gc or None) from ONE run of the image encoders (centre crop)."""
        frames = observation.encode_frames(params["obs"], obs, pc, spec)
        if not uses_step:
            return observation.global_cond(frames), None
        c = observation.global_cond(frames, observation.step_features(params["obs"], obs["timestep"], spec, cond_source))
        u = observation.global_cond(frames, observation.step_features(params["obs"], obs["timestep"], spec, "null")) \
            if is_cfg else None
        return c, u

    def _run(eps_fn, b, key):
        k_init, k_sampler = jax.random.split(key)
        x_t = jax.random.normal(k_init, (b, pc.horizon, a_dim), jnp.float32)
        return diffusion_sample(eps_fn, sched, x_t, k_sampler, method=pc.sampler,
                                num_inference_steps=pc.num_inference_steps,
                                clip_sample=pc.clip_sample, unroll=pc.sampler_unroll)

    def lam_of(obs, guidance: Guidance):
        """lambda [B] at the last observed frame's S_t (1 for cfgdp-nocfg, 0 for dp)."""
        s_t = obs["timestep"][:, -1]
        if not is_cfg:
            return jnp.full(s_t.shape, 1.0 if uses_step else 0.0, jnp.float32)
        return guidance_lambda(s_t, guidance)

    @jax.jit
    def sample_lambda(params, obs, key, lam):
        """CFG sampling with an explicit lam [B] (or scalar); single branch if not a CFG variant."""
        # cast once, outside the denoising loop (a no-op in float32)
        params = observation.cast_params(params, compute_dtype)
        c, u = _conds(params, obs)
        b = c.shape[0]
        if u is None:
            return _run(eps_fn_of(params, c), b, key)
        eps2 = eps_fn_of(params, jnp.concatenate([c, u], axis=0))

        def eps_fn(x, k):
            e = eps2(jnp.concatenate([x, x], axis=0), k)
            return cfg_mix(e[:b], e[b:], lam)

        return _run(eps_fn, b, key)

    @jax.jit
    def sample(params, obs, key, guidance: Guidance):
        """(normalised action chunk [B, horizon, A], lam [B]) with the given guidance schedule
        (its values are traced: a new lambda_max, S_t0 or tau compiles nothing)."""
        lam = lam_of(obs, guidance)
        return sample_lambda(params, obs, key, lam), lam

    def _sample_branch(params, obs, key, cond: bool):
        params = observation.cast_params(params, compute_dtype)
        c, u = _conds(params, obs)
        gc = c if (cond or u is None) else u
        return _run(eps_fn_of(params, gc), c.shape[0], key)

    _sample_branch_jit = jax.jit(_sample_branch, static_argnums=3)

    def sample_branch(params, obs, key, cond: bool = True):
        """One branch only (cond=True: conditional; False: unconditional), [B, horizon, A]."""
        return _sample_branch_jit(params, obs, key, bool(cond))

    return Policy(name=name, init=init, loss=loss, sample=sample, obs_horizon=pc.obs_horizon,
                  horizon=pc.horizon, action_horizon=pc.action_horizon, execution="chunk",
                  sample_lambda=sample_lambda if is_cfg else None,
                  sample_branch=sample_branch if is_cfg else None)
