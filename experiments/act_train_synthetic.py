"""Train ACT with the default config through the generic training loop on SYNTHETIC episodes.

A stand-in for `make train POLICY=act` while the simulator's demos are not available: the
episodes follow the data contract (data/episode.py) with 64x64 images, so the per-step cost
is the real one; only the content differs (smooth joint trajectories with a per-episode phase,
and a bright square whose position follows the phase in both cameras). Reports the wall time
of the whole run and the validation L1 of the z = 0 policy at initialisation and at every
kept checkpoint, into <run>/act_synthetic_summary.json.

    python experiments/act_train_synthetic.py --run runs/act-synthetic [--episodes 40] [key=value ...]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from cfgdp_jax.runtime import setup_environment

setup_environment()  # an entry point: before jax starts

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cfgdp_jax.config import get_config  # noqa: E402
from cfgdp_jax.data.dataset import dataset_from_episodes  # noqa: E402
from cfgdp_jax import checkpoint  # noqa: E402
from cfgdp_jax.data.windows import build_window_index, gather_windows  # noqa: E402
from cfgdp_jax.policies import api  # noqa: E402
from cfgdp_jax.policies.normalizer import normalize_batch  # noqa: E402
from cfgdp_jax.training import train  # noqa: E402


def synthetic_episode(T_len: int, seed: int, split: str, hw: int = 64) -> dict:
    rng = np.random.default_rng(seed)
    t = np.arange(T_len, dtype=np.float64)
    phase, speed = rng.uniform(0, 2 * np.pi), rng.uniform(0.04, 0.06)
    ang = speed * t + phase
    q = (0.6 * np.sin(ang[:, None] + np.arange(7)[None] * 0.7)
         + 0.1 * np.sin(3 * ang[:, None])).astype(np.float32)
    head = np.full((T_len, hw, hw, 3), 40, np.uint8)
    wrist = np.full((T_len, hw, hw, 3), 90, np.uint8)
    cx = ((np.cos(ang) + 1) / 2 * (hw - 10)).astype(int)
    cy = ((np.sin(ang) + 1) / 2 * (hw - 10)).astype(int)
    for i in range(T_len):
        head[i, cy[i]:cy[i] + 8, cx[i]:cx[i] + 8] = (250, 200, 60)
        wrist[i, cx[i]:cx[i] + 10, cy[i]:cy[i] + 10] = (30, 220, 250)
    action = np.concatenate([q[1:], q[-1:]], axis=0)
    return dict(head=head, wrist=wrist, qpos=q, qvel=np.gradient(q, axis=0).astype(np.float32),
                action=action, timestep=np.arange(T_len, dtype=np.int32),
                cycles=np.zeros(T_len, np.int32), bolt_angle=np.zeros(T_len, np.float32),
                grasped=np.zeros(T_len, bool), in_end_zone=np.zeros(T_len, bool),
                phase=np.zeros(T_len, np.int32),
                meta=dict(seed=seed, workpiece_pose=dict(x=0.0, y=0.0, yaw=0.0),
                          required_cycles=2, length=T_len, success=True, split=split,
                          source="scripted"))


def val_l1(policy, params, fns, rows) -> float:
    """Mean |chunk(z=0) - demo chunk| in normalised units over the given validation windows."""
    pc = fns.cfg.policy

    @jax.jit
    def one(rows_b):
        raw = gather_windows(fns.data, rows_b, obs_horizon=pc.obs_horizon, horizon=pc.horizon)
        b = normalize_batch(fns.normalizer, raw)
        obs = {k: v for k, v in b.items() if k != "action"}
        return jnp.mean(jnp.abs(policy.sample(params, obs, None, fns.guidance)[0] - b["action"]))

    rows = np.resize(rows, (-(-len(rows) // 64) * 64, rows.shape[1]))  # whole batches of 64
    vals = [float(one(jnp.asarray(rows[i:i + 64]))) for i in range(0, len(rows), 64)]
    return float(np.mean(vals))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default="runs/act-synthetic")
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--length", type=int, default=250)
    ap.add_argument("overrides", nargs="*", metavar="key=value")
    args = ap.parse_args(argv)
    cfg = get_config(args.config, ["policy.name=act", *args.overrides])
    n_val = max(1, int(round(args.episodes * cfg.data.val_fraction)))
    eps = [synthetic_episode(args.length, s, "val" if s < n_val else "train", cfg.sim.image_height)
           for s in range(args.episodes)]
    ds = dataset_from_episodes(eps)
    t0 = time.time()
    code = train.train_run(cfg, ds, args.run, progress=True)
    wall = time.time() - t0
    if code != 0:
        return code

    run = api.load_run(args.run)
    fns = train.make_train(run.cfg, ds, policy=run.policy, normalizer=run.normalizer)
    pc = run.cfg.policy
    rows = build_window_index(ds.episode_ends, ds.split == "val", horizon=pc.horizon,
                              pad_before=pc.obs_horizon - 1, pad_after=pc.action_horizon - 1)
    rows = rows[np.linspace(0, len(rows) - 1, min(len(rows), 512)).round().astype(int)]
    curve = {0: val_l1(run.policy, run.policy.init(jax.random.fold_in(jax.random.PRNGKey(run.cfg.train.seed), 0x1A17)), fns, rows)}
    for step, path in checkpoint.list_checkpoints(os.path.join(args.run, "checkpoints")):
        r = api.load_run(args.run, checkpoint_path=path)
        curve[int(step)] = val_l1(r.policy, r.params, fns, rows)
    metrics = [json.loads(line) for line in open(os.path.join(args.run, "metrics.jsonl"))]
    summary = {"wall_s": round(wall, 1), "train_steps": run.cfg.train.num_steps,
               "batch_size": run.cfg.train.batch_size, "episodes": args.episodes,
               "length": args.length, "val_l1_by_step (EMA params, z=0)": curve,
               "val_rows": [m for m in metrics if "val_loss" in m]}
    print(json.dumps(summary, indent=2))
    with open(os.path.join(args.run, "act_synthetic_summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
