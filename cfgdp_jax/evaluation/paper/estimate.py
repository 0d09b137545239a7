"""The time estimate `cfgdp paper` prints at its start: the work left, and seconds from one
measured evaluation and policy call."""

from __future__ import annotations

import json
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import config as config_lib
from cfgdp_jax.config import ConfigError
from cfgdp_jax.evaluation import closed_loop, lambda_study
from cfgdp_jax.evaluation.evaluate import EVAL_VERSION
from cfgdp_jax.policies.api import LoadedRun, batched_act, inference_params
from cfgdp_jax.policies.base import spec_cameras
from cfgdp_jax.sim.scripted import cached_env
from cfgdp_jax.training.train import make_train
from cfgdp_jax.evaluation.paper.scope import Scope, FULL, run_dir, CONTROL_NAME, selected_overrides, film_rows

_log = logging.getLogger(__name__)


STUDY_MAX_STEPS = 300


COMPILE_THREADS = 2  # the estimate's warm-up compiles this many training configs at once


FILM_RENDER_S = 75.0  # rendering + encoding the three films, measured on the 2-core CPU (docs/evaluation.md)


def work_of(scope: Scope) -> dict:
    """The scope's work besides training, in the estimate's units: closed-loop evaluations per
    seed (Table I and the rows beyond it), control evaluations, lambda-study settings, film rows
    and sampled chunks (lambda sweeps, the study's MSE, entropy)."""
    settings = scope.study_settings()
    c = scope.chunks()
    return {"evals_per_seed": len(scope.table_rows()) + len(scope.extra_rows()),
            "control_evals": len(scope.control_policies()), "study_settings": settings,
            "film_rows": len(film_rows(scope)),
            "chunks": (c["sweep"] if scope.lambda_sweep else 0) + settings * c["study_per_setting"]
            + (c["entropy"] if scope.entropy() else 0)}


def _has_eval(out_dir: Path, episodes: int) -> bool:
    """out_dir holds a finished evaluation of `episodes` rollouts by this evaluation code (for
    the estimate only: evaluate.is_complete decides what is reused)."""
    try:
        st = json.loads((out_dir / "metrics.json").read_text())["settings"]
        return st["version"] == EVAL_VERSION and st["episodes"] == episodes
    except (OSError, ValueError, KeyError, TypeError):
        return False


def finished_work(root: Path, config: str, seeds: int, scope: Scope, *, episodes: int, control_episodes: int,
                  reports_root) -> dict:
    """What a rerun of `cfgdp paper` will reuse, in work_of's units, from the files on disk:
    finished test evaluations (per seed and row; the chosen schedule's row counted when its
    directory has one), control evaluations, lambda-study settings rolled out and whether their
    validation MSE is there, and the finished Fig. 6 sweep and Fig. 5 entropy."""
    cfg_run = run_dir(root, "cfgdp", config, 0)
    try:
        study_rows = json.loads((cfg_run / scope.sub("lambda_study") / "study.json").read_text())["rows"]
    except (OSError, ValueError, KeyError, TypeError):
        study_rows = []
    n = scope.study_settings()
    chosen_ov: tuple = ()
    if len(study_rows) == n and all("success_rate" in r for r in study_rows):  # the constant row's directory
        try:
            chosen_ov = selected_overrides(lambda_study.choose_schedule({"rows": study_rows})[0])
        except (ConfigError, KeyError, TypeError):
            chosen_ov = ()
    rows = {**scope.table_rows(), **scope.extra_rows(chosen_ov)}
    evals = sum(_has_eval(run_dir(root, pol, config, k) / sub, episodes)
                for k in range(seeds) for pol, sub, _ in rows.values())
    ctrl = sum(_has_eval(run_dir(root, pol, f"{config}-{CONTROL_NAME}", 0) / scope.sub("eval"), control_episodes)
               for pol in scope.control_policies())
    return {"evals": evals, "control_evals": ctrl,
            "study_settings": min(n, sum("success_rate" in r for r in study_rows)),
            "study_mse": len(study_rows) == n and all("mse_exec" in r for r in study_rows),
            "lambda_sweep": (cfg_run / "ablate_lambda" / "ablate_lambda.json").exists(),
            "entropy": (scope.report_dir(reports_root, config) / "entropy" / "entropy.json").exists()}


def work_seconds(one_eval: float, call_s: float, max_steps: int, *, seeds: int, episodes: int,
                 selection_episodes: int, control_episodes: int, scope: Scope = FULL,
                 finished: dict | None = None) -> tuple[float, float]:
    """(closed-loop seconds, sampling and film seconds) of the scope's work besides training, less
    what `finished` (finished_work) names as done. one_eval: one evaluation of `episodes`
    rollouts to the timeout, max_steps steps; call_s: one sampling call of batch `episodes`."""
    w, c = work_of(scope), scope.chunks()
    f = {"evals": 0, "control_evals": 0, "study_settings": 0, "study_mse": False, "lambda_sweep": False,
         "entropy": False, **(finished or {})}
    chunks = w["chunks"] - (w["study_settings"] * c["study_per_setting"] if f["study_mse"] else 0)
    chunks -= c["sweep"] if scope.lambda_sweep and f["lambda_sweep"] else 0
    chunks -= c["entropy"] if scope.entropy() and f["entropy"] else 0
    eval_s = max(0, seeds * w["evals_per_seed"] - f["evals"]) * one_eval
    eval_s += max(0, w["control_evals"] - f["control_evals"]) * one_eval * control_episodes / episodes
    eval_s += (one_eval * (min(STUDY_MAX_STEPS, max_steps) / max_steps)
               * max(0, w["study_settings"] - f["study_settings"]) * selection_episodes / episodes)
    eval_s += w["film_rows"] * one_eval * scope.film_seeds / episodes
    return eval_s, chunks * call_s / episodes + FILM_RENDER_S * scope.films / FULL.films


def estimate_seconds(todo: list, dataset, *, episodes: int, seeds: int, selection_episodes: int = 30,
                     control_episodes: int = 0, eval_config=None, scope: Scope = FULL, finished: dict | None = None,
                     log=_log.info) -> dict:
    """A short timed warm-up on this machine: what `cfgdp paper` will take, in seconds.

    todo: (resolved config, steps still to train[, its dataset]) per run to train (the dataset
    defaults to `dataset`: the control's runs train on their own). Per distinct config it
    compiles the training step (kept in train.py's cache, so training reuses the compile) and
    takes the median of scope.warmup_steps steps after scope.settle_steps; the closed loop is timed by 8
    control steps of `episodes` scripted rollouts with both cameras rendered (the compiled
    physics step is shared with the evaluations), worst case (every evaluation runs to the
    timeout); one CFG sampling call
    (batch `episodes`) prices the policy calls, the lambda sweeps and the entropy samples.
    eval_config: the resolved config whose closed loop and sampler are timed when `todo` has no
    cfgdp run (e.g. every training is finished), so a rerun still prints its estimate.
    finished: finished_work's dict; what it names as done is not counted again.
    Returns {'train_s', 'eval_s', 'other_s', 'total_s', 'train_step_s': {policy: s}}."""
    step_s: dict = {}
    train_s = 0.0
    # compile first, two configs at a time (XLA compiles on one core and lets go of the GIL:
    # 4 training steps in 41 s instead of 56 s on the 2-core CPU), the training step and the
    # validation (kept in train.py's cache: the trainings reuse both); then time each alone
    distinct = {config_lib.to_json(cfg): (cfg, ds[0] if ds else dataset) for cfg, _, *ds in todo}

    def compile_one(item):
        cfg, ds = item
        fns = make_train(cfg, ds)
        state, m = fns.train_step(fns.init_state(), fns.data)
        jax.block_until_ready(m)
        if fns.eval_fn is not None:
            jax.block_until_ready(fns.eval_fn(state["ema"], fns.data))
        return fns  # (not its state: a large model's would stay in memory)

    with ThreadPoolExecutor(COMPILE_THREADS) as pool:
        compiled = dict(zip(distinct, pool.map(compile_one, distinct.values())))
    for cfg, steps, *ds in todo:
        key = config_lib.to_json(cfg)
        if key not in step_s:
            fns = compiled.pop(key)
            state = fns.init_state()
            times = []
            for _ in range(scope.settle_steps + scope.warmup_steps):
                t0 = time.perf_counter()
                state, m = fns.train_step(state, fns.data)
                jax.block_until_ready(m)
                times.append(time.perf_counter() - t0)
            step_s[key] = (cfg.policy.name, float(np.median(times[scope.settle_steps:])))
            del state, fns
        train_s += steps * step_s[key][1]
    cfg0 = next((t[0] for t in todo if t[0].policy.name == "cfgdp"), eval_config or (todo[0][0] if todo else None))
    if cfg0 is None:
        return {"train_s": 0.0, "eval_s": 0.0, "other_s": 0.0, "total_s": 0.0, "train_step_s": {}}
    env = cached_env(cfg0.sim)
    ctrl = closed_loop.scripted_controller(env)._replace(needs_images=True)
    seeds_ = closed_loop.eval_seeds(episodes)
    closed_loop.closed_loop(env, ctrl, seeds_, max_steps=2)  # compile
    res = closed_loop.closed_loop(env, ctrl, seeds_, max_steps=8)
    per_step = (res.timing["physics_s"] + res.timing["render_s"]) / 8
    # one policy call of the closed loop: the evaluations' own shared program (api.batched_act)
    # on an observation window of their dtypes, so its compile is the evaluations' first
    # (parameters on the host first: a loaded run's are uncommitted arrays, and jit compiles
    # again for arguments placed otherwise, as the training state is)
    fns = make_train(cfg0, dataset)
    params = jax.tree_util.tree_map(jnp.asarray, jax.device_get(fns.init_state()["params"]))
    run = LoadedRun(fns.cfg, fns.policy, inference_params(fns.cfg, params), fns.normalizer, fns.spec, 0,
                    Path("."), fns.guidance)
    T_o = fns.policy.obs_horizon
    obs = {c.name: np.zeros((episodes, T_o, c.height, c.width, 3), np.uint8) for c in spec_cameras(fns.spec)}
    obs.update(qpos=np.zeros((episodes, T_o, fns.spec.qpos_dim), np.float32),
               timestep=np.zeros((episodes, T_o), np.float32))
    act = batched_act(run)
    jax.block_until_ready(act(run.params, obs, jax.random.PRNGKey(0), run.guidance))  # compile
    t0 = time.perf_counter()
    jax.block_until_ready(act(run.params, obs, jax.random.PRNGKey(1), run.guidance))
    call_s = time.perf_counter() - t0
    max_steps = cfg0.sim.max_steps
    one_eval = max_steps * per_step + (max_steps / cfg0.policy.action_horizon) * call_s
    eval_s, other_s = work_seconds(one_eval, call_s, max_steps, seeds=seeds, episodes=episodes,
                                   selection_episodes=selection_episodes, control_episodes=control_episodes,
                                   scope=scope, finished=finished)
    total = train_s + eval_s + other_s
    log(f"time estimate on this machine (timed warm-up): training {train_s / 60:.1f} min ("
        + ", ".join(f"{n} {1e3 * s:.1f} ms/step" for n, s in step_s.values())
        + f"), closed-loop evaluations and the lambda study <= {eval_s / 60:.1f} min, "
        + ("lambda sweeps, entropy and films" if scope.lambda_sweep or scope.entropy() else "the study's MSE and films")
        + f" ~{other_s / 60:.1f} min: about {total / 60:.0f} min in all")
    return {"train_s": train_s, "eval_s": eval_s, "other_s": other_s, "total_s": total,
            "train_step_s": {n: s for n, s in step_s.values()}}
