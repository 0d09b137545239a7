"""The clock perturbed at test time: trained runs rolled out while S_t and the task drift apart
(docs/sim.md, "Clock perturbations"; docs/evaluation.md, "The study planned").

    rows = {"dp": load_run("runs/dp-cpu-seed0"), "cfgdp": load_run("runs/cfgdp-cpu-seed0")}
    study = run_clock_study(rows, "runs/clock_study", episodes=100)

Each condition is a (hold_steps d, hold_at k, arm_speed s) triple of the env's traced task
parameters: the arm held still d control steps from the grasp (k = 0) or from the count of
cycle k while S_t counts on, or a slower arm. Every row rolls out all conditions in ONE closed
loop (conditions x episodes environments, the same test initial conditions under every
condition, so the rows and the conditions are paired by pose), which compiles nothing per
condition. No new training: the runs are the default task's.

Results go to out_dir/clock_study.json (rewritten atomically after every row; a row already
there with the same settings is kept, and so are the rows of other labels under the same
conditions, so several calls build one study) and out_dir/clock_study.png (success against d, a panel
per hold point, a line per row, the memoryless ceiling drawn).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Mapping, NamedTuple, Sequence

import jax
import numpy as np

from cfgdp_jax import fileio, tasks
from cfgdp_jax.evaluation import closed_loop, metrics
from cfgdp_jax.plotting import error_bars, pyplot
from cfgdp_jax.sim.scripted import cached_env
from cfgdp_jax.tasks.screw.metrics import memoryless_ceiling  # the study holds the arm at the screwing task's decisions

_log = logging.getLogger(__name__)

VERSION = 1


class Condition(NamedTuple):
    hold_steps: int = 0
    hold_at: int = 0
    arm_speed: float = 1.0

    @property
    def label(self) -> str:
        if self.hold_steps == 0 and self.arm_speed == 1.0:
            return "none"
        parts = []
        if self.hold_steps:
            parts.append(f"held {self.hold_steps} at " + ("the grasp" if self.hold_at == 0 else f"cycle {self.hold_at}"))
        if self.arm_speed != 1.0:
            parts.append(f"arm speed {self.arm_speed:g}")
        return ", ".join(parts)


# The planned grid: d in {0, 10, 20, 40} before cycle 1 (at the grasp) and between cycles (after
# cycle 1), and a slower arm.
CONDITIONS = (Condition(), *(Condition(d, 0) for d in (10, 20, 40)), *(Condition(d, 1) for d in (10, 20, 40)),
              Condition(arm_speed=0.7), Condition(arm_speed=0.5))


def condition_params(env, conditions: Sequence[Condition], episodes: int):
    """The env's EnvParams with a leading axis of len(conditions) x episodes: condition c for
    rollouts c * episodes ... (c + 1) * episodes - 1 (closed_loop's env_params)."""
    n = len(conditions) * int(episodes)
    base = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,)).copy(), env.default_params)
    per = lambda f, dt: np.repeat(np.asarray([getattr(c, f) for c in conditions], dt), episodes)  # noqa: E731
    for c in conditions:
        if c.hold_steps < 0 or not 0 <= c.hold_at <= int(env.sim_cfg.cycles) or not 0.0 < c.arm_speed <= 1.0:
            raise ValueError(f"clock study condition {c}: hold_steps >= 0, 0 <= hold_at <= sim.cycles="
                             f"{env.sim_cfg.cycles}, 0 < arm_speed <= 1")
    return base._replace(hold_steps=per("hold_steps", np.int32), hold_at=per("hold_at", np.int32),
                         arm_speed=per("arm_speed", np.float32))


def _settings(run, conditions, episodes: int, seed_offset: int, max_steps: int) -> dict:
    return {"version": VERSION, "run": str(run.path), "checkpoint_step": int(run.step),
            "guidance": {"lambda_max": run.guidance.lambda_max, "s_t0": run.guidance.s_t0,
                         "tau": run.guidance.tau, "mode": run.guidance.mode},
            "conditions": [c._asdict() for c in conditions], "episodes": int(episodes),
            "seed_offset": int(seed_offset), "max_steps": int(max_steps)}


def run_clock_study(rows: Mapping[str, object], out_dir, *, episodes: int = 100,
                    conditions: Sequence[Condition] = CONDITIONS, seed_offset: int = closed_loop.EVAL_SEED_BASE,
                    max_steps: int | None = None, progress: bool = True, log=_log.info) -> dict:
    """Roll every row (label -> policies/api.LoadedRun, inference overrides applied) out under
    every condition from the same `episodes` initial conditions (the test set by default) and
    summarise each (metrics.summarize: success exactly K and at least K, cycles, premature
    stops, timeouts, ... with intervals). Returns the study dict written to clock_study.json."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    conditions = tuple(Condition(*c) for c in conditions)
    if not rows or not conditions or episodes < 1:
        raise ValueError("run_clock_study: needs rows, conditions and episodes >= 1")
    path = out_dir / "clock_study.json"
    try:
        old = json.loads(path.read_text()) if path.exists() else {"rows": {}}
    except (OSError, ValueError):  # unreadable: every row is redone, the file rewritten whole
        old = {"rows": {}}
    # rows of earlier calls under the same conditions, episodes and timeout stay (one study, built by
    # several calls, e.g. one per set of inference settings); the others are dropped
    kept = {k: v for k, v in old.get("rows", {}).items() if k not in rows and isinstance(v, dict)
            and v.get("settings", {}).get("conditions") == [c._asdict() for c in conditions]
            and v["settings"].get("episodes") == int(episodes) and v["settings"].get("seed_offset") == int(seed_offset)
            and (max_steps is None or v["settings"].get("max_steps") == int(max_steps))}
    study = {"conditions": [c.label for c in conditions], "rows": dict(kept)}
    seeds = closed_loop.eval_seeds(episodes, seed_offset) * len(conditions)
    for label, run in rows.items():
        env = cached_env(run.cfg.sim)
        steps = int(max_steps or run.cfg.sim.max_steps)
        settings = _settings(run, conditions, episodes, seed_offset, steps)
        prev = old.get("rows", {}).get(label)
        if prev is not None and prev.get("settings") == settings:
            study["rows"][label] = prev
            log(f"clock study: {label} already done ({path})")
            continue
        t0 = time.perf_counter()
        res = closed_loop.closed_loop(env, closed_loop.policy_controller(run), seeds, max_steps=steps,
                                  env_params=condition_params(env, conditions, episodes),
                                  key=jax.random.PRNGKey(0), progress=progress, desc=f"clock study {label}")
        m = closed_loop.rollout_metrics_of(res, run.cfg.sim, steps)
        per = {}
        for ci, c in enumerate(conditions):
            sl = slice(ci * episodes, (ci + 1) * episodes)
            per[c.label] = metrics.summarize(metrics.select(m, sl), tasks.of(run.cfg.sim))
        study["rows"][label] = {"settings": settings, "policy": run.policy.name,
                                "required_cycles": int(run.cfg.sim.cycles), "conditions": per,
                                "success": np.asarray(m.success, bool).reshape(len(conditions), episodes).tolist()}
        fileio.write_json_atomic(path, study)
        sr = " ".join(f"{per[c.label]['success_rate']['value']:.2f}" for c in conditions)
        log(f"clock study: {label}: success {sr} ({', '.join(c.label for c in conditions)}); "
            f"{time.perf_counter() - t0:.0f} s")
    fileio.write_json_atomic(path, study)
    figure(out_dir / "clock_study.png", study, conditions)
    return study


def figure(path: Path, study: dict, conditions: Sequence[Condition]) -> None:
    """Success (exactly K, 95 % Wilson interval) against the hold d, a panel per hold point,
    a line per row; the memoryless policy's best (tasks/screw/metrics.memoryless_ceiling) dashed."""
    plt = pyplot()
    points = sorted({c.hold_at for c in conditions if c.hold_steps and c.arm_speed == 1.0})
    fig, axes = plt.subplots(1, max(1, len(points)), figsize=(4.5 * max(1, len(points)), 4.6), squeeze=False,
                             sharey=True)
    for ax, at in zip(axes[0], points or [0]):
        cs = [c for c in conditions if c.arm_speed == 1.0 and (c.hold_steps == 0 or c.hold_at == at)]
        cs.sort(key=lambda c: c.hold_steps)
        for i, (label, row) in enumerate(study["rows"].items()):
            v = np.asarray([row["conditions"][c.label]["success_rate"]["value"] for c in cs])
            lo = np.asarray([row["conditions"][c.label]["success_rate"]["lo"] for c in cs])
            hi = np.asarray([row["conditions"][c.label]["success_rate"]["hi"] for c in cs])
            d = [c.hold_steps for c in cs]
            ax.errorbar(d, v, yerr=error_bars(v, lo, hi), marker="o", ms=3, capsize=2, color=f"C{i}", label=label)
        ks = {row["required_cycles"] for row in study["rows"].values()}
        for k in ks:
            ax.axhline(memoryless_ceiling(k), ls="--", color="gray", lw=1,
                       label=f"memoryless ceiling (K={k})")
        ax.set_title("held at the grasp" if at == 0 else f"held after cycle {at}", fontsize=9)
        ax.set_xlabel("hold d (control steps; S_t counts on)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success (exactly K)")
    axes[0][0].set_ylim(-0.02, 1.02)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.06 + 0.045 * ((len(labels) + 1) // 2), 1, 1))
    fileio.save_figure_atomic(fig, path)
    plt.close(fig)
