"""`cfgdp ablate-lambda`: validation-set MSE of the predicted action chunk against lambda_max
(paper Fig. 6), optionally with closed-loop success at a few lambda_max values.

    cfgdp ablate-lambda --run runs/cfgdp-cpu-seed0 --data data/screw [--trials 10]
                        [--windows 256] [--closed-loop 0,1.1,3 --closed-loop-episodes 20]

lambda_max runs over linspace(0, 5, 21) plus 1.1 (22 values); at each value the run's guidance
schedule with that lambda_max (run.guidance, S_t0, tau and mode kept) gives
lambda(S_t) = lambda_max * sigmoid((S_t - S_t0) / tau) (or the constant), inside the sampler.
For each value and each of `--trials` sampling keys (the SAME keys at every lambda_max: common
random numbers, so the curve's shape is not sampling noise), the policy samples the chunks of
up to `--windows` validation windows (evenly spaced over the validation episodes' windows, as
the training windows pad them). MSE is in normalised action units ([-1, 1]), over the T_a
executed actions (chunk[T_o-1 : T_o-1+T_a], what the robot runs; the primary curve) and over
the whole horizon (also reported). One jitted function: lax.map over groups of
(lambda_max, trial) pairs, each group vmapped (group size bounded by --vmap-budget windows).
The closed-loop points run the same loaded run with policy.lambda_max=v applied in memory
(policies/api.with_overrides): no checkpoint reload, and the guidance values are arguments of
the compiled policy call, so the points share one compile.
Writes RUN/ablate_lambda/ (or --out): ablate_lambda.json, ablate_lambda.png.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import fileio
from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.windows import build_window_index, gather_windows
from cfgdp_jax.evaluation.evaluate import evaluate
from cfgdp_jax.plotting import error_bars, pyplot
from cfgdp_jax.policies.api import check_dataset, with_overrides
from cfgdp_jax.policies.executor import executed_slice
from cfgdp_jax.policies.normalizer import normalize_batch

_log = logging.getLogger(__name__)

ABLATE_VERSION = 1


def lambda_grid() -> np.ndarray:
    """float64 [22]: linspace(0, 5, 21) plus the paper's optimum 1.1, ascending."""
    return np.unique(np.concatenate([np.linspace(0.0, 5.0, 21), [1.1]]))


def validation_windows(run, dataset, *, max_windows: int = 256) -> tuple[dict, np.ndarray]:
    """(normalised Obs batch [M, ...], target actions float32 [M, horizon, 7] normalised) of up to
    max_windows validation windows, evenly spaced (deterministic)."""
    check_dataset(run, dataset)
    val = dataset.val_episodes()
    if len(val) == 0:
        raise ConfigError("dataset: has no validation episodes (data.val_fraction?)")
    ds = dataset.select(val)
    pol = run.policy
    index = build_window_index(ds.episode_ends, np.ones(ds.num_episodes, bool), horizon=pol.horizon,
                               pad_before=pol.obs_horizon - 1, pad_after=pol.action_horizon - 1)
    if len(index) == 0:
        raise ConfigError("dataset: validation episodes are shorter than one window")
    pick = np.unique(np.linspace(0, len(index) - 1, min(int(max_windows), len(index))).round().astype(int))
    data = {k: jnp.asarray(v) for k, v in ds.arrays().items()}
    raw = gather_windows(data, jnp.asarray(index[pick]), obs_horizon=pol.obs_horizon, horizon=pol.horizon)
    batch = normalize_batch(run.normalizer, raw)
    target = np.asarray(batch.pop("action"), np.float32)
    batch.pop("action_is_pad", None)
    return batch, target


def make_lambda_sampler(run, num_pairs: int, group: int):
    """Jitted fn(params, obs [M], keys [P, 2], lmax [P]) -> chunks [P, M, horizon, 7] (normalised)
    for P = num_pairs (lambda_max, key) pairs: lax.map over groups of `group` vmapped pairs,
    each sampled with run.guidance at that lambda_max."""
    pol, guidance = run.policy, run.guidance
    if pol.sample_lambda is None:
        raise ConfigError(f"policy.name={pol.name!r}: has no guidance factor (lambda_max) to ablate")
    n_groups = -(-num_pairs // group)

    def one(params, obs, key, lm):
        chunk, _ = pol.sample(params, obs, key, guidance.replace(lambda_max=lm))
        return chunk

    @jax.jit
    def fn(params, obs, keys, lmax):
        pad = n_groups * group - num_pairs
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, 0)]).reshape(n_groups, group, 2)
        lmax = jnp.concatenate([lmax, jnp.repeat(lmax[-1:], pad, 0)]).reshape(n_groups, group)
        out = jax.lax.map(lambda kl: jax.vmap(lambda k, l: one(params, obs, k, l))(kl[0], kl[1]),
                          (keys, lmax))
        return out.reshape((n_groups * group,) + out.shape[2:])[:num_pairs]

    return fn


def ablate(run, dataset, *, trials: int = 10, max_windows: int = 256, lambdas: Sequence[float] | None = None,
           seed: int = 0, vmap_budget: int = 512) -> dict:
    """MSE against lambda_max. Returns a dict with lambda_max [L], mse_exec / mse_horizon
    [L, trials] (per-trial means over windows), their means and stds, and the argmin."""
    if trials < 1:
        raise ConfigError(f"--trials={trials}: must be >= 1")
    lams = np.asarray(lambda_grid() if lambdas is None else lambdas, np.float64)
    obs, target = validation_windows(run, dataset, max_windows=max_windows)
    n_windows = target.shape[0]
    n_lambdas = len(lams)
    n_pairs = n_lambdas * trials
    group = int(max(1, min(n_pairs, vmap_budget // max(1, n_windows))))
    fn = make_lambda_sampler(run, n_pairs, group)
    tkeys = jax.random.split(jax.random.PRNGKey(seed), trials)  # the same keys at every lambda_max
    keys = jnp.tile(tkeys, (n_lambdas, 1))
    lmax = jnp.repeat(jnp.asarray(lams, jnp.float32), trials)
    t0 = time.perf_counter()
    chunks = np.asarray(fn(run.params, obs, keys, lmax)).reshape(n_lambdas, trials, n_windows,
                                                                 *target.shape[1:])
    wall = time.perf_counter() - t0
    pol = run.policy
    ex = executed_slice(pol.obs_horizon, pol.action_horizon)
    err = (chunks.astype(np.float64) - target[None, None].astype(np.float64)) ** 2
    mse_exec = err[:, :, :, ex].mean(axis=(2, 3, 4))  # [L, trials]
    mse_hor = err.mean(axis=(2, 3, 4))
    best = int(np.argmin(mse_exec.mean(1)))
    return {"lambda_max": lams, "mse_exec": mse_exec, "mse_horizon": mse_hor,
            "mse_exec_mean": mse_exec.mean(1), "mse_exec_std": mse_exec.std(1),
            "mse_horizon_mean": mse_hor.mean(1), "mse_horizon_std": mse_hor.std(1),
            "argmin_lambda_max": float(lams[best]), "argmin_mse_exec": float(mse_exec.mean(1)[best]),
            "argmin_lambda_max_horizon": float(lams[int(np.argmin(mse_hor.mean(1)))]),
            "windows": int(n_windows), "trials": int(trials), "vmap_group": group, "wall_s": wall}


def plot(path, res: dict, closed: dict | None = None, title: str = "") -> None:
    """Fig. 6: MSE (mean +- std over trials) against lambda_max; success rate on a twin axis."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    lm = np.asarray(res["lambda_max"])
    ax.errorbar(lm, res["mse_exec_mean"], yerr=res["mse_exec_std"], fmt="o-", ms=3, capsize=2,
                label="MSE, executed T_a actions")
    ax.plot(lm, res["mse_horizon_mean"], "s--", ms=2, alpha=0.6, label="MSE, whole horizon")
    ax.axvline(res["argmin_lambda_max"], color="g", ls=":", lw=1,
               label=f"argmin {res['argmin_lambda_max']:.2f}")
    ax.set_xlabel("lambda_max")
    ax.set_ylabel("validation MSE (normalised units)")
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if closed:
        ax2 = ax.twinx()
        xs = sorted(closed)
        v = np.array([closed[x]["value"] for x in xs])
        lo = np.array([closed[x]["lo"] for x in xs])
        hi = np.array([closed[x]["hi"] for x in xs])
        ax2.errorbar(xs, 100 * v, yerr=error_bars(v, lo, hi, 100), fmt="D-", color="C3", ms=4,
                     capsize=3, label="closed-loop success (%)")
        ax2.set_ylabel("success rate (%)")
        ax2.set_ylim(-5, 105)
        h2, l2 = ax2.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    ax.legend(handles, labels, fontsize=8)
    ax.set_title(title or "lambda_max ablation")
    fig.tight_layout()
    fileio.save_figure_atomic(fig, path)
    plt.close(fig)


def run_ablation(run, dataset, out_dir, *, trials: int = 10, max_windows: int = 256, seed: int = 0,
                 closed_loop: Sequence[float] = (), closed_loop_episodes: int = 20,
                 vmap_budget: int = 512, force: bool = False, progress: bool = True, log=_log.info,
                 overrides: Sequence[str] = ()) -> dict:
    """ablate() into out_dir (JSON + PNG), plus closed-loop success at the `closed_loop` values
    (`run` with policy.lambda_max=v applied in memory; `overrides` are those `run` was loaded
    with, recorded in the settings). Skips when complete."""
    out_dir = Path(out_dir)
    settings = {"version": ABLATE_VERSION, "checkpoint": run.path.name, "step": int(run.step),
                "trials": int(trials), "max_windows": int(max_windows), "seed": int(seed),
                "closed_loop": [float(x) for x in closed_loop],
                "closed_loop_episodes": int(closed_loop_episodes), "files": list(dataset.files)[:3],
                "overrides": list(overrides)}
    jpath = out_dir / "ablate_lambda.json"
    old = None if force else fileio.finished_result(jpath, settings, ("ablate_lambda.png",))
    if old is not None:
        log(f"{out_dir}: ablation complete with these settings; skipping (--force to redo)")
        return old
    res = ablate(run, dataset, trials=trials, max_windows=max_windows, seed=seed, vmap_budget=vmap_budget)
    closed = {}
    for lm in closed_loop:
        ov = list(overrides) + [f"policy.lambda_max={lm}"]
        sub = with_overrides(run, [f"policy.lambda_max={lm}"])
        ev = evaluate(sub, out_dir / "closed_loop" / f"lambda_{lm:g}", episodes=closed_loop_episodes,
                        record=0, force=force, overrides=ov, progress=progress,
                        log=log)
        closed[float(lm)] = ev["summary"]["success_rate"]
    out = {"settings": settings, **res, "closed_loop_success": {f"{k:g}": v for k, v in closed.items()}}
    fileio.write_json_atomic(jpath, out)
    plot(out_dir / "ablate_lambda.png", res, closed or None,
         title=f"{run.policy.name}: lambda_max ablation ({res['windows']} val windows, {trials} trials)")
    log(f"lambda_max argmin (executed actions): {res['argmin_lambda_max']:.2f} "
        f"(MSE {res['argmin_mse_exec']:.4f}); whole horizon: {res['argmin_lambda_max_horizon']:.2f}; "
        f"{res['wall_s']:.1f} s -> {out_dir}")
    return json.loads(json.dumps(fileio.to_jsonable(out)))
