"""Policies: a registry from `cfg.policy.name` to a factory `(cfg, spec) -> Policy`.

    from cfgdp_jax.policies import make_policy
    policy = make_policy(cfg, spec)      # base.Policy of pure functions

dp, cfgdp, cfgdp-nocfg and cfgdp-nostep come from diffusion.py; `act` is imported lazily from
cfgdp_jax.policies.act (function `make_act_policy(cfg, spec) -> Policy`).
"""

from __future__ import annotations

import importlib
from typing import Callable

from cfgdp_jax.config import Config, ConfigError
from cfgdp_jax.policies.base import DataSpec, Policy

_FACTORIES: dict[str, Callable[[Config, DataSpec], Policy]] = {}
_LAZY = {
    "dp": ("cfgdp_jax.policies.diffusion", "make_diffusion_policy"),
    "cfgdp": ("cfgdp_jax.policies.diffusion", "make_diffusion_policy"),
    "cfgdp-nocfg": ("cfgdp_jax.policies.diffusion", "make_diffusion_policy"),
    "cfgdp-nostep": ("cfgdp_jax.policies.diffusion", "make_diffusion_policy"),
    "act": ("cfgdp_jax.policies.act", "make_act_policy"),
}


def register_policy(name: str, factory: Callable[[Config, DataSpec], Policy]) -> None:
    """Add (or replace) a policy factory under `name`."""
    _FACTORIES[name] = factory


def policy_names() -> tuple[str, ...]:
    return tuple(sorted(set(_FACTORIES) | set(_LAZY)))


def make_policy(cfg: Config, spec: DataSpec) -> Policy:
    """The Policy named by cfg.policy.name (ConfigError naming policy.name if unknown)."""
    name = cfg.policy.name
    if name not in _FACTORIES:
        if name not in _LAZY:
            raise ConfigError(f"policy.name={name!r}: unknown policy (choose from {', '.join(policy_names())})")
        module, fn = _LAZY[name]
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            raise ConfigError(f"policy.name={name!r}: not available ({e})") from None
        _FACTORIES[name] = getattr(mod, fn)
    return _FACTORIES[name](cfg, spec)


__all__ = ["DataSpec", "Policy", "make_policy", "register_policy", "policy_names"]
