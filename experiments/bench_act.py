"""Benchmark: the cost of one ACT policy step (one environment, CPU or whatever JAX runs on).

One step = one jitted call of policy.sample on the current observation (centre crop, shared
image trunk on both cameras, transformer encoder-decoder, z = 0) followed by the temporal
ensembling update (policies/ensembling.py), i.e. what a controller at 10 Hz runs every step.
Parameters are freshly initialised (the cost does not depend on their values).

    python experiments/bench_act.py --config cpu [--n 300] [--out runs/bench/act_step.json] [key=value ...]

Prints p50 / p90 / p99 / max in milliseconds (after warm-up and compilation) as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cfgdp_jax.config import get_config  # noqa: E402
from cfgdp_jax.policies import ensembling as E  # noqa: E402
from cfgdp_jax.policies import make_policy  # noqa: E402
from cfgdp_jax.policies.base import DataSpec  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--n", type=int, default=300, help="timed steps")
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("overrides", nargs="*", metavar="key=value")
    args = ap.parse_args(argv)

    cfg = get_config(args.config, ["policy.name=act", *args.overrides])
    spec = DataSpec(image_height=cfg.sim.image_height, image_width=cfg.sim.image_width)
    policy = make_policy(cfg, spec)
    params = jax.jit(policy.init)(jax.random.PRNGKey(0))
    enabled = cfg.act.temporal_ensemble
    k, ta = cfg.act.ensemble_k, cfg.policy.action_horizon

    @jax.jit
    def policy_step(params, obs, ens):
        chunk = policy.sample(params, obs, None)[0]
        return E.step(ens, chunk, enabled=enabled, k=k, exec_horizon=ta)

    rng = np.random.default_rng(0)
    h, w = spec.image_height, spec.image_width
    obs_list = [{
        "head": jnp.asarray(rng.uniform(-1, 1, (1, 1, h, w, 3)), jnp.float32),
        "wrist": jnp.asarray(rng.uniform(-1, 1, (1, 1, h, w, 3)), jnp.float32),
        "qpos": jnp.asarray(rng.uniform(-1, 1, (1, 1, 7)), jnp.float32),
        "timestep": jnp.full((1, 1), float(i), jnp.float32),
    } for i in range(8)]
    ens = E.init(policy.horizon, spec.action_dim)
    t0 = time.perf_counter()
    ens, a = policy_step(params, obs_list[0], ens)
    a.block_until_ready()
    compile_s = time.perf_counter() - t0
    for i in range(args.warmup):
        ens, a = policy_step(params, obs_list[i % 8], ens)
    a.block_until_ready()
    times = []
    for i in range(args.n):
        t = time.perf_counter()
        ens, a = policy_step(params, obs_list[i % 8], ens)
        a.block_until_ready()
        times.append((time.perf_counter() - t) * 1e3)
    ms = np.asarray(times)
    out = {"benchmark": "act_policy_step", "config": cfg.name, "overrides": args.overrides,
           "device": str(jax.devices()[0]), "image": [h, w], "crop": [cfg.policy.crop_height,
           cfg.policy.crop_width], "hidden_dim": cfg.act.hidden_dim, "temporal_ensemble": enabled,
           "n": int(args.n), "compile_s": round(compile_s, 3),
           "p50_ms": round(float(np.percentile(ms, 50)), 3),
           "p90_ms": round(float(np.percentile(ms, 90)), 3),
           "p99_ms": round(float(np.percentile(ms, 99)), 3), "max_ms": round(float(ms.max()), 3),
           "target_ms": 20.0}
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            f.write(text + "\n")
        os.replace(tmp, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
