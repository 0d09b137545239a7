"""Diffusion numerics: noise schedules, DDPM/DDIM samplers, classifier-free guidance."""

from cfgdp_jax.diffusion.guidance import cfg_mix, guidance_lambda
from cfgdp_jax.diffusion.samplers import (ddim_step, ddim_timesteps, ddpm_mean_var, ddpm_step,
                                          sample)
from cfgdp_jax.diffusion.schedule import (NoiseSchedule, add_noise, bcast_rows, betas_for,
                                          make_schedule)

__all__ = ["cfg_mix", "guidance_lambda", "ddim_step", "ddim_timesteps", "ddpm_mean_var",
           "ddpm_step", "sample", "NoiseSchedule", "add_noise", "bcast_rows", "betas_for",
           "make_schedule"]
