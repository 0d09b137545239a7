"""`cfgdp eval`: the closed-loop evaluation of a trained run into a directory, `evaluate(run,
out_dir)` (also used by the lambda ablation's closed-loop points and `cfgdp paper`).

Writes out_dir:
    metrics.json      settings, per-rollout arrays (seed, the task's outcomes: for the
                      screwing task cycles, success, repetitive, premature_stop, timeout,
                      termination_step, completion_time_s, grasped_ever, ...; env_success,
                      lambda at the end, mean latency) and the summary of the task's metrics
                      (metrics.summarize: Wilson / bootstrap 95 % intervals); written LAST, so
                      its presence marks a complete evaluation
    traces.npz        per-frame traces [N, S, ...] (qpos, action, cycles, lam, done, ...) (no pickle)
    table.md          the summary as a markdown table
    termination_hist.png   termination-step histogram (paper Fig. 4 style)
    rollout_NNN.mcap / rollout_NNN.mp4   the first `record` rollouts (same layout as the demos,
                      meta.source rollout:<policy>, plus the /policy topic)
A rerun with the same settings skips; other settings need force=True.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Sequence

import jax
import numpy as np

from cfgdp_jax import distributed, tasks, tracking
from cfgdp_jax.config import ConfigError
from cfgdp_jax.data.mcap_io import write_episode
from cfgdp_jax.evaluation import metrics
from cfgdp_jax.evaluation import closed_loop
from cfgdp_jax.evaluation.tables import format_value, markdown_table
from cfgdp_jax.evaluation.video import write_video
from cfgdp_jax.fileio import save_figure_atomic, savez_atomic, to_jsonable, write_json_atomic, write_text_atomic
from cfgdp_jax.plotting import pyplot
from cfgdp_jax.sim.scripted import cached_env

_log = logging.getLogger(__name__)

# 2: grasped_ever / grasp_rate / cycles; 3: extra rotation, completion time over all rollouts;
# 4: success at least K (per rollout), the test range moved to 30_000_000 + i
EVAL_VERSION = 4


# ----------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------


def _cells(entry: dict, pct: bool = False, unit: str = "") -> list[str]:
    if entry.get("value") is None:
        return ["n/a", "n/a"]
    f = lambda v: format_value(v, pct, unit)  # noqa: E731
    return [f(entry["value"]), f"[{f(entry['lo'])}, {f(entry['hi'])}]"]


def table_markdown(summary: dict, title: str, task=None) -> str:
    """The summary (metrics.summarize) as a markdown table with 95 % intervals: a row per metric
    the task declares (tasks/base.Task.metrics; None: the default task)."""
    rows = [(d.label, _cells(summary[d.key], pct=d.is_rate, unit=d.unit)) for d in metrics.declared(task)]
    n = summary["success_rate"]["n"]
    lines = [f"# {title}", "", f"{n} closed-loop rollouts from held-out initial conditions; "
             "95 % intervals: Wilson (rates), percentile bootstrap (means).", ""]
    lines += markdown_table(["metric", "value", "95 % interval"], [[k, *v] for k, v in rows])
    return "\n".join(lines) + "\n"


def plot_termination_hist(path, termination: dict, *, max_steps: int, s_t0: float | None = None,
                          title: str = "") -> None:
    """Histogram(s) of termination steps (Fig. 4 style). termination: label -> int array [N];
    s_t0: the guidance schedule's S_t0 (steps), marked when given."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    bins = np.linspace(0, max_steps + 10, 42)
    for label, x in termination.items():
        ax.hist(np.asarray(x), bins=bins, alpha=0.55, label=f"{label} (n={len(x)})")
    if s_t0 is not None:
        ax.axvline(s_t0, color="k", ls="--", lw=1, label=f"S_t0 = {s_t0:.0f} (lambda = lambda_max / 2)")
    ax.axvline(max_steps, color="r", ls=":", lw=1, label="timeout")
    ax.set_xlabel("termination step (control steps, 10 Hz)")
    ax.set_ylabel("rollouts")
    ax.set_title(title or "termination-step distribution")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path)
    plt.close(fig)


def _settings(run, args_episodes: int, seed_offset: int, max_steps: int, record: int, sample_seed: int,
              overrides: Sequence[str]) -> dict:
    return {"version": EVAL_VERSION, "checkpoint": run.path.name, "checkpoint_step": int(run.step), "policy": run.policy.name,
            "episodes": int(args_episodes), "seed_offset": int(seed_offset), "max_steps": int(max_steps),
            "record": int(record), "sample_seed": int(sample_seed), "overrides": list(overrides)}


def is_complete(out_dir: Path, settings: dict) -> bool | None:
    """True if out_dir holds a complete evaluation with these settings, False if one with other
    settings, None if none (or one written by another EVAL_VERSION, or one of these settings
    that lacks a file: cut short, or copied without its recordings; both are redone)."""
    mpath = out_dir / "metrics.json"
    if not mpath.exists():
        return None
    try:
        old = json.loads(mpath.read_text()).get("settings")
    except (json.JSONDecodeError, OSError):
        return None
    if not isinstance(old, dict) or old.get("version") != settings["version"]:
        return None  # written by an older evaluation code: stale, redone (not a settings clash)
    if old != settings:
        return False
    needed = ["table.md", "termination_hist.png", "traces.npz"]
    needed += [f"rollout_{i:03d}.{ext}" for i in range(min(settings["record"], settings["episodes"]))
               for ext in ("mcap", "mp4")]
    return True if all((out_dir / f).exists() for f in needed) else None


def _relative_name(path: Path, root: Path) -> str:
    """`path` relative to `root` ("eval", "ablate_lambda/closed_loop/lambda_1.1"), else its name."""
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return path.name


def _metrics_json(settings, summary, res, m, tr, ends, episodes) -> dict:
    lam_end = tr["lam"][np.arange(episodes), ends - 1]
    calls = max(1, res.timing["calls"])
    return {"settings": settings, "summary": summary, "timing": res.timing,
            "per_rollout": {"seed": res.seeds, **metrics.as_outcomes(m),
                            "env_success": tr["success"][np.arange(episodes), ends - 1],
                            "lambda_at_end": lam_end},
            "latency_ms_per_call": res.timing["policy_s"] * 1e3 / calls}


def evaluate(run, out_dir: str | os.PathLike, *, episodes: int = 100, seed_offset: int = closed_loop.EVAL_SEED_BASE,
             record: int = 3, max_steps: int | None = None, sample_seed: int = 0, force: bool = False,
             overrides: Sequence[str] = (), progress: bool = True, log=_log.info) -> dict:
    """Closed-loop evaluation of a LoadedRun into out_dir; returns the metrics.json dict."""
    if episodes < 1:
        raise ConfigError(f"--episodes={episodes}: must be >= 1")
    if record < 0:
        raise ConfigError(f"--record={record}: must be >= 0")
    closed_loop.check_simulator_features(run)  # the closed loop drives the simulated robot
    cfg = run.cfg
    max_steps = int(max_steps or cfg.sim.max_steps)
    if max_steps < 1:
        raise ConfigError(f"--max-steps={max_steps}: must be >= 1")
    out_dir = Path(out_dir)
    settings = _settings(run, episodes, seed_offset, max_steps, record, sample_seed, overrides)
    state = is_complete(out_dir, settings)
    if state and not force:
        log(f"{out_dir}: evaluation complete with these settings; skipping (--force to redo)")
        return json.loads((out_dir / "metrics.json").read_text())
    if state is False and not force:
        raise ConfigError(f"{out_dir}/metrics.json: holds an evaluation with other settings; "
                          f"pass --force to overwrite it (or --out for another directory)")
    env = cached_env(cfg.sim)
    ctrl = closed_loop.policy_controller(run)
    seeds = closed_loop.eval_seeds(episodes, seed_offset)
    # several processes: the rollouts spread over them (closed_loop.closed_loop), process 0 writes
    writer = distributed.is_writer()
    res = closed_loop.closed_loop(env, ctrl, seeds, max_steps=max_steps, record=range(min(record, episodes)),
                        key=jax.random.PRNGKey(sample_seed), progress=progress and writer,
                        desc=f"eval {run.policy.name}", spread=True)
    task = tasks.of(cfg.sim)
    m = closed_loop.rollout_metrics_of(res, cfg.sim, max_steps)
    summary = metrics.summarize(m, task)
    tr = res.traces
    ends = np.array([closed_loop.episode_end(res, i) for i in range(episodes)])
    if not writer:
        return json.loads(json.dumps(to_jsonable(_metrics_json(settings, summary, res, m, tr, ends, episodes))))
    out_dir.mkdir(parents=True, exist_ok=True)
    savez_atomic(out_dir / "traces.npz", seeds=res.seeds, pose=res.pose, episode_length=ends,
                 **{k: tr[k] for k in ("qpos", "action", "timestep", *task.field_names, "done", "rested", "lam",
                                        "latency_ms") if k in tr})
    for ep_i, ep in enumerate(closed_loop.rollout_episodes(res, cfg.sim, source=f"rollout:{run.policy.name}")):
        write_episode(out_dir / f"rollout_{ep_i:03d}.mcap", ep, image_format=cfg.data.image_format,
                      jpeg_quality=cfg.data.jpeg_quality, overwrite=True)
        write_video(out_dir / f"rollout_{ep_i:03d}.mp4", ep, fps=cfg.sim.control_hz)
    title = f"{run.policy.name} ({run.path.parent.parent.name}, step {run.step})"
    write_text_atomic(out_dir / "table.md", table_markdown(summary, title, task))
    plot_termination_hist(out_dir / "termination_hist.png", {run.policy.name: metrics.as_outcomes(m)["termination_step"]},
                          max_steps=max_steps, s_t0=run.guidance.s_t0 or None, title=title)
    out = _metrics_json(settings, summary, res, m, tr, ends, episodes)
    write_json_atomic(out_dir / "metrics.json", out)  # last: marks the evaluation complete
    run_dir = run.path.parent.parent  # RUN/checkpoints/ckpt_*.npz: to the run's tracker, if any
    tracking.log_run_summary(run_dir, summary, _relative_name(out_dir, run_dir), step=run.step)
    sr = summary["success_rate"]
    log(f"{run.policy.name}: success {100 * sr['value']:.1f} % [{100 * sr['lo']:.1f}, {100 * sr['hi']:.1f}] "
        f"over {episodes} rollouts; {res.timing['total_s']:.1f} s (policy {res.timing['policy_s']:.1f} s, "
        f"physics {res.timing['physics_s']:.1f} s, render {res.timing['render_s']:.1f} s) -> {out_dir}")
    return json.loads(json.dumps(to_jsonable(out)))
