"""Shared, session-scoped fixtures (compile MJX and the scripted rollout once per session).

Stable fixture names, for every test module:
    sim_cfg2    SimConfig(image_height=32, image_width=40, cycles=2)   (non-square on purpose)
    sim_small   dict: {2: 3 rendered scripted episodes of sim_cfg2 (seeds SEEDS2),
                       "cfg2": sim_cfg2, "batch": SMALL_BATCH}
                Episodes are data/episode.py dicts (meta.split is None). Generate more with
                `scripted.generate_episodes(cfg, seeds, batch_size=sim_small["batch"])`: the same
                batch width reuses the compiled functions (another width recompiles, ~20 s).
    sim_dataset a Dataset of sim_small[2] (episode 2 the validation split)
    act_runs    {1: run dir of an ACT with one frame (T_o = 1, the original), 2: with the
                preset's two (T_o = 2)}: TINY, trained 4 steps on sim_dataset through
                train_run (validation, metrics and a checkpoint every 2 steps)
TINY: the overrides of the `tiny` preset for the 32x40 images of sim_small.
"""

from __future__ import annotations

from cfgdp_jax.runtime import setup_environment

# the test entry point: before any test module imports jax or mujoco; XLA compiles at LLVM -O0
# (runtime.FAST_COMPILE_XLA_FLAGS: the same programs, ~30 % less compile time for the suite)
setup_environment(fast_compile=True)

import pytest  # noqa: E402

from cfgdp_jax import cli  # noqa: E402 (imports nothing heavy)


@pytest.fixture(autouse=True)
def _cli_logging_undone():
    """A test that runs `cli.main` leaves no log handler behind: the next test's library calls
    log to the root logger, where pytest's caplog reads them."""
    yield
    cli.reset_logging()


def older_run(run, dest, drop: dict, ignore: str):
    """A copy of the run directory `run` in `dest` as code from before the settings `drop`
    ({"sim": ("task_variant", ...)}) existed wrote it: they are removed from config.json and from
    the config inside its latest checkpoint (files matching the pattern `ignore` not copied)."""
    import json
    import shutil

    from cfgdp_jax import checkpoint, fileio

    shutil.copytree(run, dest, ignore=shutil.ignore_patterns(ignore))
    saved = json.loads((dest / "config.json").read_text())
    ck = checkpoint.latest_checkpoint(dest / "checkpoints")
    arrays, meta = checkpoint.read_checkpoint(ck)
    for c in (saved, meta["config"]):
        for section, keys in drop.items():
            for k in keys:
                c[section].pop(k)
    (dest / "config.json").write_text(json.dumps(saved))
    fileio.savez_atomic(ck, compressed=False, **arrays, **{checkpoint.META_KEY: checkpoint._meta_array(meta)})
    return dest


SMALL_BATCH = 4
SEEDS2 = (0, 1, 2)
TINY = ["image_height=32", "image_width=40", "crop_height=28", "crop_width=36", "encoder_channels=8,8",
        "encoder_dim=8", "down_dims=16", "n_groups=4", "diffusion_step_embed_dim=8", "step_embed_dim=4",
        "horizon=8", "action_horizon=4", "batch_size=8", "num_steps=20", "checkpoint_every=20",
        "val_every=0", "log_every=10", "warmup_steps=5", "val_batches=1", "lr=1e-3", "num_inference_steps=4",
        "sim.max_steps=600"]  # sim_cfg2's timeout (the tiny preset's is 200), so runs and the env share compiles


@pytest.fixture(scope="session")
def sim_cfg2():
    from cfgdp_jax.config import SimConfig

    return SimConfig(image_height=32, image_width=40, cycles=2)


@pytest.fixture(scope="session")
def sim_small(sim_cfg2):
    from cfgdp_jax.sim.scripted import generate_episodes

    return {
        2: generate_episodes(sim_cfg2, SEEDS2, render=True, batch_size=SMALL_BATCH),
        "cfg2": sim_cfg2,
        "batch": SMALL_BATCH,
    }


@pytest.fixture(scope="session")
def sim_dataset(sim_small):
    from cfgdp_jax.data.dataset import dataset_from_episodes

    eps = [dict(ep, meta={**ep["meta"], "split": "val" if i == 2 else "train"}) for i, ep in enumerate(sim_small[2])]
    return dataset_from_episodes(eps)


@pytest.fixture(scope="session")
def act_runs(tmp_path_factory, sim_dataset):
    from cfgdp_jax.config import get_config
    from cfgdp_jax.training.train import train_run

    root = tmp_path_factory.mktemp("act_runs")
    runs = {}
    for t_o in (1, 2):
        cfg = get_config("tiny", TINY + ["policy.name=act", f"policy.obs_horizon={t_o}", "num_steps=4",
                                         "val_every=2", "checkpoint_every=2", "log_every=2", "warmup_steps=1"])
        runs[t_o] = root / f"act-to{t_o}"
        assert train_run(cfg, sim_dataset, runs[t_o], progress=False, log=lambda *a, **k: None) == 0
    return runs


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """Six synthetic episodes as MCAP files (32x32, 30-50 frames); episode 2 is the only
    validation one (so with two data shards only shard 0, files 0-2, has one)."""
    from cfgdp_jax.data.mcap_io import write_episode
    from cfgdp_jax.data.synthetic import synthetic_episode

    d = tmp_path_factory.mktemp("screw")
    for i in range(6):
        ep = synthetic_episode(30 + 4 * i, 32, 32, seed=i, split="val" if i == 2 else "train", pattern="square")
        write_episode(d / f"episode_{i:04d}.mcap", ep, image_format="png")
    return d
