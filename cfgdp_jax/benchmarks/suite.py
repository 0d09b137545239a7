"""The measurements of `cfgdp bench`. Each returns result rows (dicts):

    {"bench": id, "what": what was timed, "config": preset, "value": headline, "unit": its unit,
     "p50_ms" / "p99_ms" / "mean_ms" / "min_ms" / "max_ms" / "n": the repeated calls, ...details}

- peak_rates: the card's measured ceilings (a large matrix product per dtype, a large copy),
  the denominators of the training step's model-FLOPs utilisation;
- sim_throughput: physics steps/s of N vmapped task environments (MJX, task logic included);
- policy_latency: one diffusion-policy call (normalisation, both encoders, DDIM with the CFG
  mix, un-normalisation), batch 1, observation in host memory -> actions in host memory;
- act_latency: one ACT policy step (sample + temporal ensembling);
- train_throughput: samples/s of the jitted train step (gather + crop on the device, forward,
  backward, AdamW, EMA), with XLA's FLOP count of the step;
- rollout_rate: closed-loop rollouts per minute with rendering (scripted demonstrator: every
  frame of both cameras, as demo generation renders; or a policy: the frames its windows need).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax.benchmarks.timing import time_calls
from cfgdp_jax.config import Config
from cfgdp_jax.data.dataset import dataset_from_episodes
from cfgdp_jax.data.synthetic import synthetic_episodes
from cfgdp_jax.diffusion.guidance import guidance_from_config
from cfgdp_jax.evaluation import closed_loop
from cfgdp_jax.nn.layers import count_params
from cfgdp_jax.policies import executor, make_policy
from cfgdp_jax.policies import normalizer as norm_lib
from cfgdp_jax.policies.api import LoadedRun, inference_params, load_run, make_batched_act
from cfgdp_jax.policies.base import spec_cameras
from cfgdp_jax import tasks
from cfgdp_jax.sim import robot
from cfgdp_jax.training.train import data_spec, make_train, resolve_config

MATMUL_N = {"gpu": 8192, "cpu": 1024}  # square matrix product size per backend
COPY_MIB = {"gpu": 1024, "cpu": 256}


def _row(bench: str, what: str, cfg_name: str | None, value: float, unit: str, **kw) -> dict:
    return {"bench": bench, "what": what, "config": cfg_name, "value": float(value), "unit": unit, **kw}


# ----------------------------------------------------------------------------------------------
# Ceilings
# ----------------------------------------------------------------------------------------------


def peak_rates(*, repeats: int = 20, dtypes: Sequence[str] = ("bfloat16", "float32")) -> list[dict]:
    """Matrix-product TFLOP/s per dtype (XLA's default precision: on Hopper a float32 product
    runs as TF32 on the tensor cores, as the float32 training step does) and copy GB/s (bytes
    read + bytes written). Inputs are random (never zeros) and rotate among three sets."""
    backend = jax.default_backend()
    n = MATMUL_N.get(backend, MATMUL_N["gpu"])
    rows = []
    mm = jax.jit(lambda x, y: x @ y)
    for dtype in dtypes:
        mats = [jax.random.normal(jax.random.PRNGKey(i), (n, n), jnp.dtype(dtype)) for i in range(3)]
        first, t = time_calls(lambda i: mm(mats[i % 3], mats[(i + 1) % 3]), warmup=3, repeats=repeats)
        rows.append(_row("peak_matmul", f"{n}x{n} @ {n}x{n} matrix product, {dtype}", None,
                         2 * n**3 / (t["p50_ms"] / 1e3) / 1e12, "TFLOP/s", dtype=dtype, size=n, **t))
        del mats
    m = COPY_MIB.get(backend, COPY_MIB["gpu"]) * 2**20 // 4
    xs = [jax.random.uniform(jax.random.PRNGKey(10 + i), (m,), jnp.float32) for i in range(2)]
    cp = jax.jit(lambda x: x * 1.5)  # one read, one write (a bare copy may be elided)
    first, t = time_calls(lambda i: cp(xs[i % 2]), warmup=3, repeats=repeats)
    rows.append(_row("peak_copy", f"{m * 4 // 2**20} MiB float32 read + write", None,
                     2 * m * 4 / (t["p50_ms"] / 1e3) / 1e9, "GB/s", **t))
    return rows


# ----------------------------------------------------------------------------------------------
# Physics
# ----------------------------------------------------------------------------------------------


def sim_throughput(cfg: Config, envs: Sequence[int], *, steps: int = 20, repeats: int = 5) -> list[dict]:
    """Physics steps/s of N vmapped environments: a jitted lax.scan of `steps` control steps
    (each sim.substeps MJX steps + task logic) with moving arm targets; median of `repeats`."""
    env = tasks.of(cfg.sim).make_env(cfg.sim)
    home = jnp.asarray(robot.HOME_QPOS, jnp.float32)
    mask = jnp.array([1, 1, 0, 1, 1, 1, 0], jnp.float32)

    def run(state, phase):
        def body(s, t):
            a = home + 0.2 * jnp.sin(0.3 * t + phase) * mask
            return jax.vmap(env.step)(s, a), ()

        return jax.lax.scan(body, state, jnp.arange(steps, dtype=jnp.float32))[0]

    run = jax.jit(run, donate_argnums=0)
    rows = []
    for n in envs:
        state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
        phase = jnp.linspace(0.0, 6.28, n)[:, None]
        box = [state]

        def call(i):
            box[0] = run(box[0], phase)
            return box[0]

        first, t = time_calls(call, warmup=1, repeats=repeats)
        ctrl = n * steps / (t["p50_ms"] / 1e3)
        rows.append(_row("sim", f"{n} environments, {steps} control steps x {cfg.sim.substeps} substeps a call",
                         cfg.name, ctrl * cfg.sim.substeps, "physics steps/s", envs=n,
                         control_steps_per_s=round(ctrl, 1), compile_plus_first_call_s=round(first, 2), **t))
        del state, box
    return rows


# ----------------------------------------------------------------------------------------------
# Policies
# ----------------------------------------------------------------------------------------------


def _fresh_run(cfg: Config):
    """A LoadedRun with freshly initialised parameters (latency does not depend on their values)."""
    if cfg.policy.s_t0 is None:  # no dataset to resolve it from: any S_t0 costs the same
        cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, s_t0=100.0))
    spec = data_spec(cfg)
    pol = make_policy(cfg, spec)
    ones = np.array([[-1.0] * spec.qpos_dim, [1.0] * spec.qpos_dim])
    norm = norm_lib.fit_normalizer(ones, ones, (spec.image_height, spec.image_width),
                                   cameras=tuple(c.name for c in spec.cameras))
    return LoadedRun(cfg, pol, inference_params(cfg, pol.init(jax.random.PRNGKey(0))), norm, spec, 0, Path("-"),
                     guidance_from_config(cfg.policy))


def _raw_windows(run, batch: int, count: int = 4) -> list[dict]:
    t_o = run.policy.obs_horizon
    rng = np.random.default_rng(0)
    return [{**{c.name: rng.integers(0, 255, (batch, t_o, c.height, c.width, 3), dtype=np.uint8)
                for c in spec_cameras(run.spec)},
             "qpos": rng.uniform(-1, 1, (batch, t_o, run.spec.qpos_dim)).astype(np.float32),
             "timestep": np.tile(np.arange(t_o, dtype=np.float32) + 40 * i, (batch, 1))}
            for i in range(count)]


def policy_latency(cfg: Config, *, calls: int = 200, batch: int = 1, warmup: int = 20) -> list[dict]:
    """One diffusion-policy call (api.make_batched_act: one jitted function), host -> host:
    uint8 windows in numpy in, actions [B, T_a, 7] in numpy out; inputs rotate over 4 windows.
    Freshly initialised parameters of cfg (the time does not depend on their values)."""
    run = _fresh_run(cfg)
    act = make_batched_act(run)
    wins = _raw_windows(run, batch)
    first, t = time_calls(lambda i: np.asarray(act(run.params, wins[i % 4], jax.random.PRNGKey(i), run.guidance)[0]),
                          warmup=warmup, repeats=calls, sync=lambda x: x)
    p = cfg.policy
    what = (f"{run.policy.name}: {p.sampler.upper()}-{p.num_inference_steps}"
            f"{' + CFG' if run.policy.sample_lambda is not None else ''}, batch {batch}, "
            f"{p.compute_dtype}, host -> host")
    return [_row("policy", what, cfg.name, t["p50_ms"], "ms p50", policy=run.policy.name,
                 compute_dtype=p.compute_dtype, batch=batch, params=count_params(run.params),
                 compile_plus_first_call_s=round(first, 2), **t)]


def act_latency(cfg: Config, *, steps: int = 300, warmup: int = 20) -> list[dict]:
    """One ACT step as the closed loop runs it (executor.ensemble_program: policy
    sample + temporal-ensembling update, one jitted call), batch 1, host -> host like `policy`;
    freshly initialised parameters of cfg."""
    run = _fresh_run(cfg)
    init_fn, step_fn = executor.ensemble_program(run)
    norm = norm_lib.device_arrays(run.normalizer)
    wins = _raw_windows(run, 1)
    box = [init_fn(1)]

    def call(i):
        box[0], a, _ = step_fn(run.params, norm, wins[i % 4], box[0], jax.random.PRNGKey(i), run.guidance)
        return np.asarray(a)

    first, t = time_calls(call, warmup=warmup, repeats=steps, sync=lambda x: x)
    return [_row("act", "act: sample + temporal ensembling, batch 1, host -> host", cfg.name,
                 t["p50_ms"], "ms p50", compile_plus_first_call_s=round(first, 2), **t)]


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


def _flops(cost) -> float | None:
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    if not cost:
        return None
    f = cost.get("flops")
    return float(f) if f is not None and f > 0 else None


def synthetic_train(cfg: Config, *, episodes: int = 4, length: int = 60):
    """(resolved cfg, make_train's TrainFns) on synthetic device-resident episodes of the
    preset's image size: the training step that `train` and experiments/profile_train.py time."""
    ds = dataset_from_episodes(synthetic_episodes(episodes, length, cfg.sim.image_height, cfg.sim.image_width))
    cfg = resolve_config(cfg, ds)
    return cfg, make_train(cfg, ds)


def train_throughput(cfg: Config, *, steps: int = 30, warmup: int = 3, episodes: int = 4,
                     length: int = 60, peaks: Sequence[dict] = ()) -> list[dict]:
    """Samples/s of `make_train`'s jitted step at the preset's batch and image size, on
    synthetic device-resident episodes (batches gathered and cropped inside the step, as in
    `cfgdp train`). FLOPs per step: XLA's cost analysis of the lowered step (a multiply-add
    counts 2); `mfu` = achieved FLOP/s over the measured matrix-product peak of the dtype."""
    cfg, fns = synthetic_train(cfg, episodes=episodes, length=length)
    t0 = time.perf_counter()
    state = fns.init_state()
    lowered = fns.train_step.lower(state, fns.data)
    flops = _flops(lowered.cost_analysis())
    step = lowered.compile()
    box = [state]

    def call(i):
        box[0], m = step(box[0], fns.data)
        return m

    jax.block_until_ready(call(0))
    first = time.perf_counter() - t0
    _, t = time_calls(call, warmup=warmup, repeats=steps)
    b = cfg.train.batch_size
    sec = t["p50_ms"] / 1e3
    compute_dtype = cfg.policy.compute_dtype
    extra = {"batch_size": b, "image": [cfg.sim.image_height, cfg.sim.image_width],
             "crop": [cfg.policy.crop_height, cfg.policy.crop_width],
             "image_downsample": cfg.policy.image_downsample, "policy": cfg.policy.name,
             "params": count_params(box[0]["params"]), "compute_dtype": compute_dtype,
             "devices_used": fns.placement.num_devices, "compile_plus_first_step_s": round(first, 2)}
    if flops:
        extra["gflop_per_step"] = round(flops / 1e9, 1)
        extra["gflop_per_sample"] = round(flops / b / 1e9, 2)
        extra["achieved_tflops"] = round(flops / sec / 1e12, 2)
        peak = next((r["value"] for r in peaks if r["bench"] == "peak_matmul" and r["dtype"] == compute_dtype), None)
        if peak:
            extra["mfu"] = round(flops / sec / 1e12 / peak, 3)
    return [_row("train", f"{cfg.policy.name} train step, batch {b}, {compute_dtype}", cfg.name, b / sec,
                 "samples/s", **extra, **t)]


# ----------------------------------------------------------------------------------------------
# Closed loop with rendering
# ----------------------------------------------------------------------------------------------


def rollout_rate(cfg: Config, *, controller: str = "scripted", episodes: int = 100,
                 run_dir: str | None = None) -> list[dict]:
    """Closed-loop rollouts per minute, all `episodes` vmapped together, rendering included.

    controller 'scripted': the demonstrator, every frame of both cameras rendered (what demo
    generation renders; it stops when the episodes end). 'policy': the diffusion policy of
    `run_dir` (or freshly initialised parameters, which never finish: every rollout then runs
    to sim.max_steps, the worst case), rendering the frames its observation windows need.
    A first 16-step loop of the same size compiles everything; it is reported apart."""
    if controller == "scripted":
        env = tasks.of(cfg.sim).make_env(cfg.sim)
        ctrl = closed_loop.scripted_controller(env, obs_horizon=cfg.policy.obs_horizon)
        record = range(episodes)
    elif controller == "policy":
        run = load_run(run_dir) if run_dir else _fresh_run(cfg)
        cfg = run.cfg
        env = tasks.of(cfg.sim).make_env(cfg.sim)
        ctrl = closed_loop.policy_controller(run)
        record = ()
    else:
        raise ValueError(f"rollout_rate: controller={controller!r} must be 'scripted' or 'policy'")
    t0 = time.perf_counter()
    closed_loop.closed_loop(env, ctrl, closed_loop.eval_seeds(episodes), record=record, max_steps=16)  # compiles, same shapes
    first = time.perf_counter() - t0
    res = closed_loop.closed_loop(env, ctrl, closed_loop.eval_seeds(episodes), record=record)
    tm = res.timing
    frames = int(res.traces["done"].shape[1])
    steps = int(np.sum(~res.traces["done"][:, :-1])) + episodes  # control steps actually simulated
    who = "scripted demonstrator" if controller == "scripted" else (
        f"{ctrl.name} ({run_dir})" if run_dir else f"{ctrl.name}, untrained (runs to max_steps)")
    return [_row("rollouts", f"{who}: {episodes} rollouts vmapped, "
                 f"{cfg.sim.image_height}x{cfg.sim.image_width} head + wrist", cfg.name,
                 episodes / tm["total_s"] * 60.0, "rollouts/min", controller=controller, episodes=episodes,
                 frames=frames, env_steps=steps, total_s=round(tm["total_s"], 2),
                 render_s=round(tm["render_s"], 2), policy_s=round(tm["policy_s"], 2),
                 physics_s=round(tm["physics_s"], 2), policy_calls=tm["calls"],
                 success=int(np.sum(res.traces["success"][:, -1])), trained_run=run_dir,
                 warmup_s=round(first, 2), n=1)]
