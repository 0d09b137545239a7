"""Policies: `make_policy(cfg, spec) -> Policy` for every name of config.POLICY_NAMES.

    from cfgdp_jax.policies import make_policy
    policy = make_policy(cfg, spec)      # base.Policy of pure functions

Which factory builds a policy is its entry in the policy registry (config.POLICIES): dp, cfgdp,
cfgdp-nocfg and cfgdp-nostep come from diffusion.py, act from act.py. A new policy: a factory
`(cfg, spec) -> Policy` in its own module and its entry there (docs/ARCHITECTURE.md, "Adding a
policy").
"""

from __future__ import annotations

import importlib

from cfgdp_jax.config import Config, ConfigError, policy_entry
from cfgdp_jax.policies.base import DataSpec, Policy


def policy_factory(name: str):
    """The `(cfg, spec) -> Policy` of policy `name`: its registry entry's factory, imported."""
    target = policy_entry(name).factory
    module, _, attr = target.partition(":")
    if not module.startswith("cfgdp_jax.policies.") or not attr:
        raise ConfigError(f"policy {name!r}: factory {target!r} is not a module:function in cfgdp_jax.policies")
    return getattr(importlib.import_module(module), attr)


def make_policy(cfg: Config, spec: DataSpec) -> Policy:
    """The Policy named by cfg.policy.name (ConfigError naming policy.name if unknown)."""
    return policy_factory(cfg.policy.name)(cfg, spec)


__all__ = ["DataSpec", "Policy", "make_policy", "policy_factory"]
