"""Physics benchmark: env control steps/s and physics steps/s for N vmapped environments.

    python experiments/bench_sim.py --envs 256                       # CPU
    python experiments/bench_sim.py --envs 1024 4096 16384 --steps 50  # GPU

For each N: reset N envs, jit a lax.scan of `--steps` control steps of vmapped env.step (each
= sim.substeps MJX physics steps + task logic) with demonstrator-like actions (a hold target
plus a small per-env sinusoid, so the arm moves), time compile (first call), then `--repeats`
timed calls with block_until_ready. Prints one JSON object per N, then a summary list.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
# Physics only: no OpenGL needed (a GPU machine may have no EGL library for MuJoCo's renderer).
os.environ.setdefault("MUJOCO_GL", "disable")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402


def bench(env, n_envs: int, steps: int, repeats: int) -> dict:
    from cfgdp_jax.sim import scene

    keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
    state = jax.jit(jax.vmap(env.reset))(keys)
    home = jnp.asarray(scene.HOME_QPOS, jnp.float32)
    phase = jnp.linspace(0.0, 6.28, n_envs)[:, None]

    def run(state):
        def body(s, t):
            a = home + 0.2 * jnp.sin(0.3 * t + phase) * jnp.array([1, 1, 0, 1, 1, 1, 0], jnp.float32)
            return jax.vmap(env.step)(s, a), ()

        s, _ = jax.lax.scan(body, state, jnp.arange(steps, dtype=jnp.float32))
        return s

    run = jax.jit(run)
    t0 = time.perf_counter()
    out = run(state)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = run(out)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    best = min(times)
    ctrl = n_envs * steps / best
    return {"envs": n_envs, "control_steps_per_s": ctrl, "physics_steps_per_s": ctrl * env.sim_cfg.substeps,
            "compile_plus_first_call_s": compile_s, "best_call_s": best, "median_call_s": sorted(times)[len(times) // 2],
            "steps_per_call": steps, "repeats": repeats, "substeps": env.sim_cfg.substeps,
            "device": str(jax.devices()[0]), "backend": jax.default_backend()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", type=int, nargs="+", default=[256])
    p.add_argument("--steps", type=int, default=20, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--config", default="cpu")
    p.add_argument("overrides", nargs="*", metavar="key=value")
    args = p.parse_args(argv)
    from cfgdp_jax.config import ConfigError, get_config
    from cfgdp_jax.sim.env import make_env

    try:
        cfg = get_config(args.config, args.overrides)
    except ConfigError as e:
        print(f"bench_sim: error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    env = make_env(cfg.sim)
    setup_s = time.perf_counter() - t0
    results = []
    for n in args.envs:
        r = bench(env, n, args.steps, args.repeats)
        r["make_env_s"] = setup_s
        print(json.dumps(r), flush=True)
        results.append(r)
    print(json.dumps({"summary": [{k: r[k] for k in ("envs", "control_steps_per_s", "physics_steps_per_s",
                                                      "compile_plus_first_call_s")} for r in results]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
