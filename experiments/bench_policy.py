"""Latency of one policy call: DDIM-10 with the CFG mix, batch 1, from raw observations.

    .venv/bin/python experiments/bench_policy.py [--run runs/cfgdp-cpu-seed0] [--config cpu]
        [--policy cfgdp] [--calls 200] [--batch 1] [key=value ...]

Without --run the policy has freshly initialised parameters (latency does not depend on their
values). The timed function is `make_batched_act`: normalisation, both image encoders once,
10 denoising steps with conditional and unconditional branches in one batched U-Net call each,
and un-normalisation, all one jitted call. Prints p50 / p99 / mean in ms and writes JSON to
--out (default runs/bench/bench_policy.json).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax
import numpy as np

from cfgdp_jax.config import get_config
from cfgdp_jax.nn.layers import count_params
from cfgdp_jax.policies import make_policy
from cfgdp_jax.policies import normalizer as nz
from cfgdp_jax.policies.api import LoadedRun, inference_params, load_run, make_batched_act
from cfgdp_jax.policies.base import DataSpec


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", default=None)
    p.add_argument("--config", default="cpu")
    p.add_argument("--policy", default="cfgdp")
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--out", default="runs/bench/bench_policy.json")
    p.add_argument("overrides", nargs="*")
    a = p.parse_args(argv)
    if a.run:
        run = load_run(a.run)
    else:
        cfg = get_config(a.config, list(a.overrides) + [f"policy.name={a.policy}", "policy.s_t0=100"])
        spec = DataSpec(cfg.sim.image_height, cfg.sim.image_width, s_t0=100.0, s_scale=float(cfg.sim.max_steps))
        pol = make_policy(cfg, spec)
        norm = nz.fit_normalizer(np.array([[-1.0] * 7, [1.0] * 7]), np.array([[-1.0] * 7, [1.0] * 7]),
                                 (spec.image_height, spec.image_width))
        run = LoadedRun(cfg, pol, inference_params(cfg, pol.init(jax.random.PRNGKey(0))), norm, spec, 0, Path("-"))
    cfg, b, t_o = run.cfg, a.batch, run.policy.obs_horizon
    h, w = run.spec.image_height, run.spec.image_width
    rng = np.random.default_rng(0)
    obs = {"head": rng.integers(0, 255, (b, t_o, h, w, 3), dtype=np.uint8),
           "wrist": rng.integers(0, 255, (b, t_o, h, w, 3), dtype=np.uint8),
           "qpos": rng.uniform(-1, 1, (b, t_o, 7)).astype(np.float32),
           "timestep": np.tile(np.arange(t_o, dtype=np.float32) + 100, (b, 1))}
    act = make_batched_act(run)
    t = time.perf_counter()
    np.asarray(act(run.params, obs, jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - t
    ts = []
    for i in range(a.calls):
        t = time.perf_counter()
        np.asarray(act(run.params, obs, jax.random.PRNGKey(i)))  # includes host <-> device copies
        ts.append((time.perf_counter() - t) * 1e3)
    ts = np.asarray(ts)
    res = {"policy": run.policy.name, "config": cfg.name, "batch": b, "calls": a.calls,
           "sampler": cfg.policy.sampler, "compute_dtype": cfg.policy.compute_dtype, "num_inference_steps": cfg.policy.num_inference_steps,
           "params": count_params(run.params), "compile_s": round(compile_s, 2),
           "p50_ms": round(float(np.percentile(ts, 50)), 3), "p99_ms": round(float(np.percentile(ts, 99)), 3),
           "mean_ms": round(float(ts.mean()), 3), "device": str(jax.devices()[0]),
           "loadavg_1min": round(os.getloadavg()[0], 2)}
    print(json.dumps(res, indent=2))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
