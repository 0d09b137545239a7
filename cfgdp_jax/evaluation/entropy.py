"""`cfgdp entropy`: conditional entropy H(A_t | O_t) over time (paper Fig. 5).

    cfgdp entropy --runs runs/cfgdp-nocfg-cpu-seed0 runs/cfgdp-nostep-cpu-seed0 runs/cfgdp-cpu-seed0
                  --data data/screw [--episodes 20] [--stride 4] [--samples 100] [--out runs/entropy]

For every `--stride`-th observation window along the first `--episodes` validation episodes
(one window per frame t, padded at the start as in training), the policy draws `--samples`
Monte-Carlo samples of its action chunk. Two estimates per frame: H of the first action a_t
(chunk index T_o - 1: the paper's Fig. 5) and H of the executed chunk, the mean over its T_a
executed actions of the same per-action estimate (what the robot runs before it observes
again). Each of the 7 dimensions is
binned into 100 equal bins over [-1, 1] (metrics.histogram_entropy, nats); the per-dimension
entropies and their sum are reported. The sum bounds the entropy of the joint (binned) 7-D
distribution from above (subadditivity); with 100 samples a 100^7-bin joint histogram would be
meaningless, which is why the sum of marginals is the estimator. Samples are vmapped (one key
per sample) over a block of timesteps per call (the timesteps are the batch); one jitted
function per run. Time is aligned on each episode's termination step (t - T_end, T_end = the
episode's last frame) and averaged over episodes, with a 95 % percentile-bootstrap band over
the episodes at each aligned step (metrics.bootstrap_interval). A dimension the demos never move (the
upper-arm roll, `normalizer.action_fixed`) is executed as its constant whatever the network
samples, so its entropy is 0 by definition (not the histogram of an ignored output).
Writes OUT/entropy.csv (run, policy, episode, t, t_rel, H_dim0..6, H_sum, H_chunk_sum),
OUT/entropy.json and OUT/entropy.png.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import time
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cfgdp_jax import config as config_lib
from cfgdp_jax import fileio
from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.windows import gather_windows
from cfgdp_jax.evaluation.metrics import bootstrap_interval, histogram_entropy
from cfgdp_jax.plotting import pyplot
from cfgdp_jax.policies import api
from cfgdp_jax.policies.api import check_dataset, shared_fn
from cfgdp_jax.policies.executor import executed_slice
from cfgdp_jax.policies.normalizer import normalize_batch

_log = logging.getLogger(__name__)

ENTROPY_VERSION = 1  # of the estimator and entropy.json; a result of another version is redone


def make_entropy_fn(run, samples: int, bins: int = 100):
    """fn(params, obs [B] normalised, key) -> (entropy of the first action [B, 7], entropy of
    the executed chunk [B, 7] (mean over its T_a actions), both nats, and the executed chunks
    [samples, B, T_a, 7]) with `samples` Monte-Carlo samples per window, under the run's
    guidance. The jitted function takes the guidance as an argument and is shared by the runs
    that differ only in it (policies/api.shared_fn): another schedule compiles nothing."""
    inner = shared_fn(run, f"entropy/{int(samples)}/{int(bins)}", lambda: _entropy_fn(run, samples, bins))
    fixed = run.normalizer.action_fixed
    fixed = jnp.asarray(np.zeros(run.spec.action_dim, bool) if fixed is None else np.asarray(fixed, bool))
    return lambda params, obs, key: inner(params, fixed, obs, key, run.guidance)


def _entropy_fn(run, samples: int, bins: int):
    """The jitted program of make_entropy_fn: the run's held dimensions (`fixed`, its
    normaliser's action_fixed) are an argument, as shared_fn asks."""
    pol = run.policy
    ex = executed_slice(pol.obs_horizon, pol.action_horizon)

    @jax.jit
    def fn(params, fixed, obs, key, guidance):
        keys = jax.random.split(key, samples)
        chunk = jax.vmap(lambda k: pol.sample(params, obs, k, guidance)[0][:, ex])(keys)  # [S, B, T_a, 7]
        h = histogram_entropy(jnp.moveaxis(chunk, 0, 2), bins=bins, low=-1.0, high=1.0)  # [B, T_a, 7]
        # a dimension that is constant in the demos is executed as that constant whatever the
        # network outputs (normalizer.action_fixed): its action entropy is 0
        h = jnp.where(fixed, 0.0, h)
        return h[:, 0], h.mean(axis=1), chunk

    return fn


def episode_windows(run, dataset, e: int) -> dict:
    """Normalised observation windows of every frame of episode e (padded at the start)."""
    sl = dataset.episode_slice(e)
    T = sl.stop - sl.start
    T_o = run.policy.obs_horizon
    rows = np.stack([np.full(T, sl.start), np.full(T, sl.stop - 1), np.arange(T) + sl.start - (T_o - 1)], 1)
    data = {k: jnp.asarray(v[sl.start:sl.stop]) for k, v in dataset.arrays().items()}
    rows = rows - sl.start
    raw = gather_windows(data, jnp.asarray(rows, jnp.int32), obs_horizon=T_o, horizon=T_o)
    b = normalize_batch(run.normalizer, raw)
    b.pop("action", None)
    b.pop("action_is_pad", None)
    return b


def conditional_entropy(run, dataset, episodes: Sequence[int], *, samples: int = 100, block: int = 16,
                        seed: int = 0, bins: int = 100, stride: int = 1) -> list[dict]:
    """Per episode: {"episode", "t" [T'], "t_rel" [T'], "H" [T', 7], "H_chunk" [T', 7]} (nats)
    at every `stride`-th frame, counted back from the termination step (so t_rel = 0 is kept)."""
    check_dataset(run, dataset)
    if stride < 1:
        raise ConfigError(f"--stride={stride}: must be >= 1")
    fn = make_entropy_fn(run, samples, bins)
    key = jax.random.PRNGKey(seed)
    out = []
    for e in episodes:
        obs = episode_windows(run, dataset, int(e))
        T = int(obs["qpos"].shape[0])
        t = np.arange(T - 1, -1, -stride)[::-1]
        obs = {k: v[jnp.asarray(t)] for k, v in obs.items()}
        hs, hc = [], []
        for b0 in range(0, len(t), block):
            sub = {k: v[b0:b0 + block] for k, v in obs.items()}
            n = int(sub["qpos"].shape[0])
            if n < block:  # pad to the block size: one compiled shape
                sub = {k: jnp.concatenate([v, jnp.repeat(v[-1:], block - n, 0)]) for k, v in sub.items()}
            h, h_chunk, _ = fn(run.params, sub, jax.random.fold_in(jax.random.fold_in(key, int(e)), b0))
            hs.append(np.asarray(h)[:n])
            hc.append(np.asarray(h_chunk)[:n])
        out.append({"episode": int(e), "t": t, "t_rel": t - (T - 1),
                    "H": np.concatenate(hs).astype(np.float64), "H_chunk": np.concatenate(hc).astype(np.float64)})
    return out


def aligned_mean(per_episode: list[dict], field: str = "H", band: bool = False):
    """(t_rel [L] ascending, mean summed entropy [L], number of episodes [L]) over episodes,
    aligned on their termination step; with band=True also (lo [L], hi [L]), the 95 %
    percentile bootstrap of the mean over the episodes present at each step."""
    steps = np.unique(np.concatenate([p["t_rel"] for p in per_episode]))
    vals = {int(s): [] for s in steps}
    for p in per_episode:
        for tr, h in zip(p["t_rel"], p[field].sum(1)):
            vals[int(tr)].append(float(h))
    mean = np.array([np.mean(vals[int(s)]) for s in steps])
    cnt = np.array([len(vals[int(s)]) for s in steps])
    if not band:
        return steps, mean, cnt
    lo, hi = np.array([bootstrap_interval(np.asarray(vals[int(s)]), num_resamples=2000) for s in steps]).T
    return steps, mean, cnt, lo, hi


def write_csv(path, rows: list[tuple[str, str, dict]], action_names) -> None:
    buf = io.StringIO()
    dims = [f"H_{n}" for n in action_names]
    buf.write(",".join(["run", "policy", "episode", "t", "t_rel", *dims, "H_sum", "H_chunk_sum"]) + "\n")
    for label, policy, p in rows:
        for i in range(len(p["t"])):
            h = p["H"][i]
            buf.write(",".join([label, policy, str(p["episode"]), str(int(p["t"][i])), str(int(p["t_rel"][i])),
                                *(f"{x:.5f}" for x in h), f"{h.sum():.5f}", f"{p['H_chunk'][i].sum():.5f}"]) + "\n")
    fileio.write_text_atomic(path, buf.getvalue())


def plot(path, curves: dict, title: str = "") -> None:
    """curves: label -> {"first": (t_rel, mean, lo, hi), "chunk": (...)}. Fig. 5 style: the
    first action (left, the paper's) and the executed chunk (right), 95 % bootstrap bands."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    for ax, part, name in ((axes[0], "first", "first action a_t"), (axes[1], "chunk", "executed chunk (mean over T_a)")):
        for i, (label, c) in enumerate(curves.items()):
            t, h, lo, hi = c[part]
            ax.plot(t, h, lw=1.3, color=f"C{i}", label=label)
            ax.fill_between(t, lo, hi, color=f"C{i}", alpha=0.2, lw=0)
        ax.axvline(0, color="k", ls="--", lw=1, label="termination step")
        ax.set_xlabel("control steps relative to the episode's termination")
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("sum over 7 dims of H(a_d | O_t) (nats)")
    axes[0].legend(fontsize=8)
    fig.suptitle(title or "conditional entropy (100 bins per dimension; bands: 95 % bootstrap over episodes)",
                 fontsize=9)
    fig.tight_layout()
    fileio.save_figure_atomic(fig, path)
    plt.close(fig)


def run_entropy(runs: Sequence, dataset, out_dir, *, episodes: int = 20, samples: int = 100,
                block: int = 16, seed: int = 0, stride: int = 4, labels: Sequence[str] | None = None,
                force: bool = False, log=_log.info) -> dict:
    """Entropy curves of every LoadedRun in `runs` on the same validation episodes -> out_dir
    (entropy.json, .csv, .png). Skipped (the old entropy.json returned) when out_dir holds a
    complete result of the same settings: runs (checkpoint, step, resolved config), episodes,
    samples, block, seed, stride, demos."""
    if samples < 2:
        raise ConfigError(f"--samples={samples}: must be >= 2")
    if episodes < 1:
        raise ConfigError(f"--episodes={episodes}: must be >= 1")
    val = dataset.val_episodes()
    if len(val) == 0:
        raise ConfigError("dataset: has no validation episodes (data.val_fraction?)")
    eps = [int(e) for e in val[:episodes]]
    labels = list(labels) if labels else [r.path.parent.parent.name for r in runs]
    out_dir = Path(out_dir)
    settings = {"version": ENTROPY_VERSION, "episodes": eps, "samples": int(samples), "block": int(block),
                "seed": int(seed), "stride": int(stride), "files": list(dataset.files)[:3],
                "runs": [{"label": label, "checkpoint": str(r.path), "step": int(r.step),
                          "config": hashlib.sha256(config_lib.to_json(r.cfg).encode()).hexdigest()[:16]}
                         for label, r in zip(labels, runs)]}
    jpath = out_dir / "entropy.json"
    old = None if force else fileio.finished_result(jpath, settings, ("entropy.csv", "entropy.png"))
    if old is not None:
        log(f"{out_dir}: entropy complete with these settings; skipping (--force to redo)")
        return old
    rows, curves, summary = [], {}, {}
    for label, r in zip(labels, runs):
        t0 = time.perf_counter()
        per = conditional_entropy(r, dataset, eps, samples=samples, block=block, seed=seed, stride=stride)
        t_rel, mean_h, cnt, lo, hi = aligned_mean(per, "H", band=True)
        tc, mean_c, _, lo_c, hi_c = aligned_mean(per, "H_chunk", band=True)
        curves[f"{label} ({r.policy.name})"] = {"first": (t_rel, mean_h, lo, hi), "chunk": (tc, mean_c, lo_c, hi_c)}
        rows += [(label, r.policy.name, p) for p in per]
        last = t_rel > -10
        summary[label] = {"policy": r.policy.name, "mean_H_sum": float(np.nanmean(mean_h)),
                          "mean_H_sum_last10": float(np.nanmean(mean_h[last])),
                          "mean_H_chunk_sum": float(np.nanmean(mean_c)),
                          "mean_H_chunk_sum_last10": float(np.nanmean(mean_c[last])),
                          "wall_s": time.perf_counter() - t0}
        log(f"{label}: mean summed entropy {summary[label]['mean_H_sum']:.3f} nats (chunk "
            f"{summary[label]['mean_H_chunk_sum']:.3f}; last 10 steps {summary[label]['mean_H_sum_last10']:.3f}); "
            f"{summary[label]['wall_s']:.1f} s")
    write_csv(out_dir / "entropy.csv", rows, api.run_features(runs[0]).action_names)
    plot(out_dir / "entropy.png", curves)
    res = {"settings": settings, "episodes": eps, "samples": samples, "bins": 100, "stride": stride, "runs": summary,
           "estimator": "per frame: sum over the 7 action dimensions of the plug-in entropy of "
                        f"{samples} samples binned in 100 equal bins over [-1, 1] (an upper bound of "
                        "the joint binned entropy); chunk: the mean of that over the T_a executed "
                        "actions; mean over episodes aligned on their termination step, 95 % "
                        "percentile bootstrap over episodes"}
    fileio.write_json_atomic(jpath, res)
    return json.loads(json.dumps(fileio.to_jsonable(res)))
