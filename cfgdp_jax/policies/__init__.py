"""Policies: `make_policy(cfg, spec) -> Policy` for every name of config.POLICY_NAMES.

    from cfgdp_jax.policies import make_policy
    policy = make_policy(cfg, spec)      # base.Policy of pure functions

dp, cfgdp, cfgdp-nocfg and cfgdp-nostep (config.DIFFUSION_POLICIES) come from diffusion.py,
act from act.py. A new policy: a factory `(cfg, spec) -> Policy` in its own module, its name
in config.POLICY_NAMES and a branch below (docs/ARCHITECTURE.md).
"""

from __future__ import annotations

from cfgdp_jax.config import DIFFUSION_POLICIES, POLICY_NAMES, Config, ConfigError
from cfgdp_jax.policies.act import make_act_policy
from cfgdp_jax.policies.base import DataSpec, Policy
from cfgdp_jax.policies.diffusion import make_diffusion_policy


def make_policy(cfg: Config, spec: DataSpec) -> Policy:
    """The Policy named by cfg.policy.name (ConfigError naming policy.name if unknown)."""
    name = cfg.policy.name
    if name in DIFFUSION_POLICIES:
        return make_diffusion_policy(cfg, spec)
    if name == "act":
        return make_act_policy(cfg, spec)
    raise ConfigError(f"policy.name={name!r}: unknown policy (choose from {', '.join(POLICY_NAMES)})")


__all__ = ["DataSpec", "Policy", "make_policy"]
