"""Diffusion numerics: noise schedules, DDPM/DDIM samplers, classifier-free guidance."""

from cfgdp_jax.diffusion.guidance import (Guidance, cfg_mix, guidance_from_config, guidance_lambda,
                                          make_guidance)
from cfgdp_jax.diffusion.samplers import (ddim_step, ddim_timesteps, ddpm_mean_var, ddpm_step,
                                          sample)
from cfgdp_jax.diffusion.schedule import (NoiseSchedule, add_noise, bcast_rows, betas_for,
                                          make_schedule)

__all__ = ["Guidance", "cfg_mix", "guidance_from_config", "guidance_lambda", "make_guidance", "ddim_step", "ddim_timesteps", "ddpm_mean_var",
           "ddpm_step", "sample", "NoiseSchedule", "add_noise", "bcast_rows", "betas_for",
           "make_schedule"]
