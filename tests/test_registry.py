"""The policy registry (config.POLICIES): every policy's factory, config section, preset and
inference settings, and the places that read them instead of naming policies."""

from __future__ import annotations

import dataclasses

import pytest

from cfgdp_jax import config as C
from cfgdp_jax.config import ConfigError, get_config
from cfgdp_jax.policies import executor, make_policy, policy_factory
from cfgdp_jax.policies.base import DataSpec


@pytest.mark.parametrize("name", C.POLICY_NAMES)
def test_every_entry_builds_its_policy(name):
    cfg = get_config("tiny", [f"policy.name={name}", "policy.s_t0=10"])
    pol = make_policy(cfg, DataSpec(image_height=cfg.sim.image_height, image_width=cfg.sim.image_width))
    assert pol.name == name and pol.execution in executor.MODES
    entry = C.policy_entry(name)
    assert entry.section is None or entry.section in {f.name for f in dataclasses.fields(C.Config)}
    for path in entry.inference_settings:  # settings of its own section, and inference ones
        assert path.split(".")[0] == entry.section and path in C.INFERENCE_SETTINGS
        assert not C.is_training_setting(path)


def test_unknown_names_are_refused_naming_the_field():
    with pytest.raises(ConfigError, match=r"policy.name='nope': unknown policy \(choose from dp, cfgdp"):
        get_config("tiny", ["policy.name=nope"])
    with pytest.raises(ConfigError, match="policy.name='nope'"):
        policy_factory("nope")
    with pytest.raises(ConfigError, match="act-step"):  # the message lists the variants too
        C.policy_settings("nope")


def test_sections_presets_and_variants_come_from_the_entries():
    assert C.policy_sections() == ("act",)
    assert C.unused_sections("dp") == ("act",) and C.unused_sections("act") == ()
    assert C.is_training_setting("act.hidden_dim") and not C.is_training_setting("act.z_mode")
    # ACT's preset changes the cpu preset's training, and an explicit override still wins
    assert get_config("cpu", ["policy.name=act"]).train.num_steps == 8000
    assert get_config("cpu", ["policy.name=act", "train.num_steps=5"]).train.num_steps == 5
    assert get_config("cpu", ["policy.name=dp"]).train.num_steps == get_config("cpu").train.num_steps
    assert C.policy_settings("act-step") == ("policy.name=act", "act.step_token=true")
    assert C.policy_settings("cfgdp-nostep") == ("policy.name=cfgdp-nostep",)


def test_a_new_entry_is_taken_by_name(monkeypatch):
    """An entry is all the config layer needs of a policy: its name validates, its preset
    applies, its section counts as another policy's for the rest, and its factory is resolved."""
    entry = C.PolicyEntry("cfgdp_jax.policies.diffusion:make_diffusion_policy", section="act",
                          preset=lambda base: {"train.num_steps": 7})
    monkeypatch.setitem(C.POLICIES, "dp2", entry)
    assert get_config("tiny", ["policy.name=dp2"]).train.num_steps == 7
    assert C.unused_sections("dp2") == ()
    from cfgdp_jax.policies.diffusion import make_diffusion_policy

    assert policy_factory("dp2") is make_diffusion_policy
    monkeypatch.setitem(C.POLICIES, "bad", C.PolicyEntry("os:getcwd"))
    with pytest.raises(ConfigError, match="not a module:function in cfgdp_jax.policies"):
        policy_factory("bad")


def test_inference_casts_only_policies_that_sample_in_compute_dtype():
    import numpy as np

    from cfgdp_jax.policies.api import inference_params

    params = {"w": np.ones(2, np.float32)}
    for name in ("dp", "act"):
        cfg = get_config("tiny", [f"policy.name={name}", "policy.compute_dtype=bfloat16"])
        out = inference_params(cfg, params)
        assert str(out["w"].dtype) == ("bfloat16" if C.policy_entry(name).compute_dtype else "float32")
