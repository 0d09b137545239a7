"""Training throughput of one preset: samples/s of the jitted train step (issue 6's measure).

    python experiments/bench_train_step.py --config paper [--policy cfgdp] [--steps 30] [key=value ...]
    (e.g. policy.compute_dtype=bfloat16, train.devices=1 vs train.devices=all for the scaling)

Builds `make_train` on small synthetic episodes at the preset's image size (the step's cost does
not depend on the pixel values; batches are gathered on the device from device-resident
frames, as in `cfgdp train`), compiles the step, runs `--warmup` steps, then times `--steps`
steps one by one with block_until_ready and reports the median and p99 step time and
samples/s = batch_size / median. Prints JSON (and writes it to --out if given).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
os.environ.setdefault("MUJOCO_GL", "disable")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import numpy as np  # noqa: E402


def synthetic_episodes(n: int, length: int, h: int, w: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        t = np.arange(length)
        q = np.stack([0.5 * np.sin(2 * np.pi * t / 40 + j + i) for j in range(7)], 1).astype(np.float32)
        z = np.zeros(length)
        eps.append({"head": rng.integers(0, 255, (length, h, w, 3), dtype=np.uint8),
                    "wrist": rng.integers(0, 255, (length, h, w, 3), dtype=np.uint8),
                    "qpos": q, "qvel": np.zeros_like(q), "action": np.roll(q, -1, 0),
                    "timestep": t.astype(np.int32), "cycles": z.astype(np.int32),
                    "bolt_angle": z.astype(np.float32), "grasped": z.astype(bool),
                    "in_end_zone": z.astype(bool), "phase": z.astype(np.int32),
                    "meta": {"seed": i, "workpiece_pose": {"x": 0.0, "y": 0.0, "yaw": 0.0},
                             "required_cycles": 2, "length": length, "success": True,
                             "split": "val" if i == 0 else "train", "source": "synthetic"}})
    return eps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="cpu")
    p.add_argument("--policy", default="cfgdp")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--length", type=int, default=60)
    p.add_argument("--out", default=None)
    p.add_argument("overrides", nargs="*", metavar="key=value")
    a = p.parse_args(argv)
    from cfgdp_jax.config import get_config
    from cfgdp_jax.data.dataset import dataset_from_episodes
    from cfgdp_jax.nn.layers import count_params
    from cfgdp_jax.training.train import make_train, resolve_config

    cfg = get_config(a.config, [f"policy.name={a.policy}", *a.overrides])
    ds = dataset_from_episodes(synthetic_episodes(a.episodes, a.length, cfg.sim.image_height, cfg.sim.image_width))
    cfg = resolve_config(cfg, ds)
    fns = make_train(cfg, ds)
    t0 = time.perf_counter()
    state = fns.init_state()
    state, m = fns.train_step(state, fns.data)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    for _ in range(a.warmup):
        state, m = fns.train_step(state, fns.data)
    jax.block_until_ready(m)
    times = []
    for _ in range(a.steps):
        t = time.perf_counter()
        state, m = fns.train_step(state, fns.data)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    med = float(np.median(times))
    out = {"config": a.config, "policy": a.policy, "batch_size": cfg.train.batch_size,
           "image": [cfg.sim.image_height, cfg.sim.image_width], "params": count_params(state["params"]),
           "compile_plus_first_step_s": round(compile_s, 2), "median_step_ms": round(med * 1e3, 2),
           "p99_step_ms": round(float(np.quantile(times, 0.99)) * 1e3, 2),
           "samples_per_s": round(cfg.train.batch_size / med, 1), "steps_timed": a.steps,
           "loss_last": float(m["loss"]), "device": str(jax.devices()[0]), "backend": jax.default_backend(),
           "devices_used": fns.placement.num_devices, "compute_dtype": cfg.policy.compute_dtype}
    print(json.dumps(out, indent=1))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
