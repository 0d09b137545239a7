"""Shared, session-scoped fixtures (compile MJX and the scripted rollout once per session).

Stable fixture names, for every test module:
    sim_cfg2    SimConfig(image_height=32, image_width=40, cycles=2)   (non-square on purpose)
    sim_cfg3    the same with cycles=3
    sim_small   dict: {2: 3 rendered scripted episodes of sim_cfg2 (seeds SEEDS2),
                       3: 2 rendered scripted episodes of sim_cfg3 (seeds SEEDS3),
                       "cfg2": sim_cfg2, "cfg3": sim_cfg3, "batch": SMALL_BATCH}
                Episodes are data/episode.py dicts (meta.split is None). Generate more with
                `rollout.generate_episodes(cfg, seeds, batch_size=sim_small["batch"])`: the same
                batch width reuses the compiled functions (another width recompiles, ~20 s).
"""

from __future__ import annotations

from cfgdp_jax.runtime import setup_environment

setup_environment()  # the test entry point: before any test module imports jax or mujoco

import pytest  # noqa: E402

SMALL_BATCH = 4
SEEDS2 = (0, 1, 2)
SEEDS3 = (10, 11)


@pytest.fixture(scope="session")
def sim_cfg2():
    from cfgdp_jax.config import SimConfig

    return SimConfig(image_height=32, image_width=40, cycles=2)


@pytest.fixture(scope="session")
def sim_cfg3(sim_cfg2):
    import dataclasses

    return dataclasses.replace(sim_cfg2, cycles=3)


@pytest.fixture(scope="session")
def sim_small(sim_cfg2, sim_cfg3):
    from cfgdp_jax.sim.rollout import generate_episodes

    return {
        2: generate_episodes(sim_cfg2, SEEDS2, render=True, batch_size=SMALL_BATCH),
        3: generate_episodes(sim_cfg3, SEEDS3, render=True, batch_size=SMALL_BATCH),
        "cfg2": sim_cfg2,
        "cfg3": sim_cfg3,
        "batch": SMALL_BATCH,
    }
