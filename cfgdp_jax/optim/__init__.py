"""Hand-rolled optimisation over pytrees: AdamW, LR schedules, EMA, global-norm clipping."""

from cfgdp_jax.optim.adamw import Optimizer, adamw, default_decay_mask
from cfgdp_jax.optim.clip import clip_by_global_norm, global_norm
from cfgdp_jax.optim.ema import ema_decay, ema_init, ema_update
from cfgdp_jax.optim.schedules import constant, linear_warmup, warmup_cosine

__all__ = ["Optimizer", "adamw", "default_decay_mask", "clip_by_global_norm", "global_norm",
           "ema_decay", "ema_init", "ema_update", "constant", "linear_warmup", "warmup_cosine"]
