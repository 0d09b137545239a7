"""`cfgdp eval`: closed-loop evaluation of a trained run from held-out initial conditions.

    cfgdp eval --run runs/cfgdp-cpu-seed0 [--episodes 100] [--record 3] [--force] [key=value ...]

Writes RUN/eval/ (or --out):
    metrics.json      settings, per-rollout arrays (seed, cycles, success, repetitive,
                      premature_stop, timeout, termination_step, completion_time_s,
                      grasped_ever, env_success, lambda at the end, mean latency) and the summary
                      (metrics.summarize: Wilson / bootstrap 95 % intervals); written LAST, so
                      its presence marks a complete evaluation
    traces.npz        per-frame traces [N, S, ...] (qpos, action, cycles, lam, done, ...) (no pickle)
    table.md          the summary as a markdown table
    termination_hist.png   termination-step histogram (paper Fig. 4 style)
    rollout_NNN.mcap / rollout_NNN.mp4   the first --record rollouts (same layout as the demos,
                      meta.source rollout:<policy>, plus the /policy topic)
A rerun with the same settings skips; other settings need --force. key=value overrides apply to
the run's saved config (inference settings: policy.lambda_max, policy.s_t0, sim.max_steps, ...);
--config is ignored (the run's own config is used).
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import json
from pathlib import Path
from typing import Sequence

import jax
import numpy as np

from cfgdp_jax import config as C
from cfgdp_jax.config import ConfigError
from cfgdp_jax.evaluation import metrics as M
from cfgdp_jax.evaluation import rollout as R
from cfgdp_jax.fileio import save_figure_atomic, savez_atomic, to_jsonable, write_json_atomic, write_text_atomic

EVAL_VERSION = 3  # 2: grasped_ever / grasp_rate / cycles; 3: extra rotation, completion time over all rollouts


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ----------------------------------------------------------------------------------------------
# Loading a run with inference overrides
# ----------------------------------------------------------------------------------------------

_FROZEN_FIELDS = ("sim.image_height", "sim.image_width", "policy.name", "policy.obs_horizon",
                  "policy.horizon", "policy.crop_height", "policy.crop_width",
                  "policy.image_downsample")


def load_run_with_overrides(run_dir: str | os.PathLike, overrides: Sequence[str] = ()):
    """policies/api.load_run, then `key=value` overrides applied to its saved config (the
    policy is rebuilt; its parameters must still fit). Raises ConfigError naming the field."""
    from cfgdp_jax.policies import make_policy
    from cfgdp_jax.policies.api import load_run

    run = load_run(run_dir)
    overrides = list(overrides or [])
    if not overrides:
        return run
    cfg = C.apply_overrides(run.cfg, overrides)
    cfg.validate()
    old, new = C.to_dict(run.cfg), C.to_dict(cfg)
    for f in _FROZEN_FIELDS:
        sec, name = f.split(".")
        if old[sec][name] != new[sec][name]:
            raise ConfigError(f"{f}: cannot be changed at evaluation time (the run was trained "
                              f"with {old[sec][name]!r})")
    spec = run.spec._replace(s_t0=float(cfg.policy.s_t0 if cfg.policy.s_t0 is not None else run.spec.s_t0))
    policy = make_policy(cfg, spec)
    template = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    same = jax.tree_util.tree_structure(template) == jax.tree_util.tree_structure(run.params) and all(
        a.shape == b.shape for a, b in zip(jax.tree_util.tree_leaves(template), jax.tree_util.tree_leaves(run.params)))
    if not same:
        raise ConfigError(f"overrides {' '.join(overrides)}: change the model's shapes; only inference "
                          f"settings can be overridden at evaluation time")
    return run._replace(cfg=cfg, policy=policy, spec=spec)


# ----------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------


def _fmt(entry: dict, pct: bool = False, unit: str = "") -> str:
    if entry.get("value") is None:
        return "n/a | n/a"
    f = (lambda v: f"{100 * v:.1f} %") if pct else (lambda v: f"{v:.2f}{unit}")
    return f"{f(entry['value'])} | [{f(entry['lo'])}, {f(entry['hi'])}]"


def table_markdown(summary: dict, title: str) -> str:
    """The summary (metrics.summarize) as a markdown table with 95 % intervals."""
    rows = [("success rate", _fmt(summary["success_rate"], pct=True)),
            ("repetitive actions (cycles beyond K)", _fmt(summary["repetitive_actions"])),
            ("repetitive actions (extra bolt rotation / 60 deg)", _fmt(summary["repetitive_rotation"])),
            ("premature stops", _fmt(summary["premature_stop_rate"], pct=True)),
            ("timeouts", _fmt(summary["timeout_rate"], pct=True)),
            ("handle grasped (at any step)", _fmt(summary["grasp_rate"], pct=True)),
            ("cycles counted", _fmt(summary["cycles"])),
            ("completion time, all rollouts, timeouts at the limit (s)", _fmt(summary["completion_time_s"])),
            ("completion time, successful rollouts (s)", _fmt(summary["completion_time_success_s"])),
            ("termination step", _fmt(summary["termination_step"]))]
    n = summary["success_rate"]["n"]
    lines = [f"# {title}", "", f"{n} closed-loop rollouts from held-out initial conditions; "
             "95 % intervals: Wilson (rates), percentile bootstrap (means).", "",
             "| metric | value | 95 % interval |", "| --- | --- | --- |"]
    lines += [f"| {k} | {v} |" for k, v in rows]
    return "\n".join(lines) + "\n"


def plot_termination_hist(path, termination: dict, *, max_steps: int, expected: float | None = None,
                          title: str = "") -> None:
    """Histogram(s) of termination steps (Fig. 4 style). termination: label -> int array [N]."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    bins = np.linspace(0, max_steps + 10, 42)
    for label, x in termination.items():
        ax.hist(np.asarray(x), bins=bins, alpha=0.55, label=f"{label} (n={len(x)})")
    if expected is not None:
        ax.axvline(expected, color="k", ls="--", lw=1, label=f"mean demo length {expected:.0f}")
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
    settings, None if none (or one written by another EVAL_VERSION, which is redone)."""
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
    return all((out_dir / f).exists() for f in needed)


def evaluate(run, out_dir: str | os.PathLike, *, episodes: int = 100, seed_offset: int = R.EVAL_SEED_BASE,
             record: int = 3, max_steps: int | None = None, sample_seed: int = 0, force: bool = False,
             overrides: Sequence[str] = (), progress: bool = True, log=print) -> dict:
    """Closed-loop evaluation of a LoadedRun into out_dir; returns the metrics.json dict."""
    from cfgdp_jax.data.mcap_io import write_episode
    from cfgdp_jax.evaluation.video import write_video
    from cfgdp_jax.sim.rollout import cached_env

    if episodes < 1:
        raise ConfigError(f"--episodes={episodes}: must be >= 1")
    if record < 0:
        raise ConfigError(f"--record={record}: must be >= 0")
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
    ctrl = R.policy_controller(run)
    seeds = R.eval_seeds(episodes, seed_offset)
    res = R.closed_loop(env, ctrl, seeds, max_steps=max_steps, record=range(min(record, episodes)),
                        key=jax.random.PRNGKey(sample_seed), progress=progress,
                        desc=f"eval {run.policy.name}")
    m = R.rollout_metrics_of(res, cfg.sim, max_steps)
    summary = M.summarize(m)
    out_dir.mkdir(parents=True, exist_ok=True)
    tr = res.traces
    ends = np.array([R.episode_end(res, i) for i in range(episodes)])
    savez_atomic(out_dir / "traces.npz", seeds=res.seeds, pose=res.pose, episode_length=ends,
                 **{k: tr[k] for k in ("qpos", "action", "timestep", "cycles", "bolt_angle", "grasped",
                                        "in_end_zone", "phase", "done", "rested", "lam", "latency_ms")})
    for ep_i, ep in enumerate(R.rollout_episodes(res, cfg.sim, source=f"rollout:{run.policy.name}")):
        write_episode(out_dir / f"rollout_{ep_i:03d}.mcap", ep, image_format=cfg.data.image_format,
                      jpeg_quality=cfg.data.jpeg_quality, overwrite=True)
        write_video(out_dir / f"rollout_{ep_i:03d}.mp4", ep, fps=cfg.sim.control_hz)
    title = f"{run.policy.name} ({run.path.parent.parent.name}, step {run.step})"
    write_text_atomic(out_dir / "table.md", table_markdown(summary, title))
    plot_termination_hist(out_dir / "termination_hist.png", {run.policy.name: m.termination_step},
                          max_steps=max_steps, expected=run.spec.s_t0 or None, title=title)
    lam_end = tr["lam"][np.arange(episodes), ends - 1]
    calls = max(1, res.timing["calls"])
    out = {"settings": settings, "summary": summary, "timing": res.timing,
           "per_rollout": {"seed": res.seeds, "cycles": m.cycles, "success": m.success,
                           "repetitive": m.repetitive, "premature_stop": m.premature_stop,
                           "timeout": m.timeout, "termination_step": m.termination_step,
                           "completion_time_s": m.completion_time_s, "grasped_ever": m.grasped_ever,
                           "extra_rotation": m.extra_rotation,
                           "env_success": tr["success"][np.arange(episodes), ends - 1],
                           "lambda_at_end": lam_end},
           "latency_ms_per_call": res.timing["policy_s"] * 1e3 / calls}
    write_json_atomic(out_dir / "metrics.json", out)  # last: marks the evaluation complete
    sr = summary["success_rate"]
    log(f"{run.policy.name}: success {100 * sr['value']:.1f} % [{100 * sr['lo']:.1f}, {100 * sr['hi']:.1f}] "
        f"over {episodes} rollouts; {res.timing['total_s']:.1f} s (policy {res.timing['policy_s']:.1f} s, "
        f"physics {res.timing['physics_s']:.1f} s, render {res.timing['render_s']:.1f} s) -> {out_dir}")
    return json.loads(json.dumps(to_jsonable(out)))


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run directory (with checkpoints/)")
    p.add_argument("--out", default=None, help="output directory (default RUN/eval)")
    p.add_argument("--episodes", type=int, default=100, help="closed-loop rollouts (default 100)")
    p.add_argument("--record", type=int, default=3, help="rollouts written as MCAP + MP4 (default 3)")
    p.add_argument("--set", default="test", choices=tuple(R.SEED_SETS),
                   help="initial conditions: test (reported; default) or selection (for choosing settings)")
    p.add_argument("--seed-offset", type=int, default=None,
                   help="rollout i starts from PRNGKey(offset + i) (default: the first seed of --set)")
    p.add_argument("--max-steps", type=int, default=None, help="default sim.max_steps")
    p.add_argument("--sample-seed", type=int, default=0, help="policy sampling seed")
    p.add_argument("--force", action="store_true", help="redo and overwrite a finished evaluation")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    run_ = load_run_with_overrides(args.run, args.overrides)
    out = Path(args.out) if args.out else Path(args.run) / "eval"
    offset = R.SEED_SETS[args.set] if args.seed_offset is None else args.seed_offset
    evaluate(run_, out, episodes=args.episodes, seed_offset=offset, record=args.record,
             max_steps=args.max_steps, sample_seed=args.sample_seed, force=args.force,
             overrides=args.overrides, progress=not args.no_progress)
    return 0
