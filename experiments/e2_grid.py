"""E2 (and E1) over training seeds: train the rows' runs, choose each cfgdp run's dynamic
schedule on the selection set, and roll every row out under the planned clock perturbations.

    python experiments/e2_grid.py --out runs/e2 --seeds 0 1 2 --parallel 6
    python experiments/e2_grid.py --out runs/e2-tiny --seeds 0 --config tiny --data data/screw-tiny \
        --parallel 2 --episodes 3 --max-steps 40 train.num_steps=4   # a dry run of the whole pipeline

Per seed: `cfgdp train` of dp, cfgdp, cfgdp-nocfg and act-step (ACT with S_t as a token), at
most --parallel at a time (each resumes from its checkpoints when rerun); then `cfgdp
lambda-study` of the cfgdp run (--taus 1 --lambda-max 1.1 1.5, the selection set); then
experiments/clock_e2.py with every row and clock_study.CONDITIONS (--grid) on the test set ->
OUT/clock_seedS/clock_study.json. The seeds' studies run side by side. --paper-runs runs: the
runs are `cfgdp paper`'s (runs/<policy>-<config>-seed<k>), reused when trained. Nothing is chosen on the
test set: the dynamic schedule comes from the selection set (lambda_study.choose_schedule) and
the constant row takes its lambda_max. Logs: OUT/logs/*.log.

E1: `--level mid --cycles 4 --data data/e1-mid-k4 --stages demos train study clock` writes the
level's demos (experiments/e1_overlap.py, LEVELS), trains on them, and rolls out unperturbed.
E3: add `--sim sim.bolt_sink_mm=2.5` (a visual count, for the demos and every training) and
`--demos N` (25, 50, 200) or `policy.p_uncond=0.3` (an override of every training).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from cfgdp_jax.config import policy_settings  # imports neither jax nor mujoco

ROOT = Path(__file__).resolve().parents[1]
POLICIES = {p: policy_settings(p) for p in ("dp", "cfgdp", "cfgdp-nocfg", "act-step")}


def _run(cmd: list[str], log: Path) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    with open(log, "a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT).returncode
    print(f"[{time.strftime('%H:%M:%S')}] {log.stem}: exit {rc} after {time.time() - t0:.0f} s", flush=True)
    if rc:
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {rc}); see {log}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/e2")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--config", default="cpu")
    p.add_argument("--data", default="data/screw")
    p.add_argument("--parallel", type=int, default=4, help="trainings at a time")
    p.add_argument("--episodes", type=int, default=30, help="test rollouts per row and condition")
    p.add_argument("--study-episodes", type=int, default=None,
                   help="selection rollouts per lambda setting of the study (default --episodes)")
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--stages", nargs="+", default=["train", "study", "clock"],
                   help="of demos (E1: the --level's demos into --data), train, study, clock")
    p.add_argument("--level", default=None,
                   help="E1: a timing level of experiments/e1_overlap.py (LEVELS) for the demos and every "
                        "training (sim.* settings), with --cycles; the clock stage then rolls out unperturbed")
    p.add_argument("--cycles", type=int, default=None, help="K (sim.cycles) of --level's task")
    p.add_argument("--demos", type=int, default=200, help="demos of --level")
    p.add_argument("--sim", nargs="+", default=[], metavar="sim.KEY=VALUE",
                   help="task settings for the demos and every training (E3: sim.bolt_sink_mm=2.5, a visual count)")
    p.add_argument("--policies", nargs="+", default=list(POLICIES), choices=list(POLICIES),
                   help="the rows' trainings (cfgdp always: its run gives three rows; the clock stage rolls out those trained)")
    p.add_argument("--paper-runs", default=None, metavar="RUNS",
                   help="train into (or reuse) `cfgdp paper`'s runs, RUNS/<policy>-<config>-seed<k>, instead of OUT/<policy>-seed<k>")
    p.add_argument("overrides", nargs="*", help="key=value for every training (e.g. train.num_steps=4 for a dry run)")
    a = p.parse_intermixed_args(argv)  # the positional overrides may come before or after the options
    out = Path(a.out)
    py = sys.executable
    cfgdp = [py, "-m", "cfgdp_jax.cli"]
    run = lambda pol, s: out / f"{pol}-seed{s}"  # noqa: E731
    if a.paper_runs is not None:  # the runs of `cfgdp paper` (same settings: a finished one is reused)
        from cfgdp_jax.evaluation.paper.scope import run_dir

        run = lambda pol, s: run_dir(Path(a.paper_runs), pol, a.config, s)  # noqa: E731
    sim_settings: list[str] = []
    if a.level is not None:  # E1: the task of a timing level, for the demos and every training
        sys.path.insert(0, str(ROOT / "experiments"))
        from e1_overlap import level_config

        from cfgdp_jax.config import get_config

        base = get_config(a.config).sim
        cfg = level_config(base, a.cycles or base.cycles, a.level)
        sim_settings = [f"sim.{k}={getattr(cfg, k)}" for k in ("cycles", "cycle_speed_spread", "cycle_pause_steps",
                                                                "max_steps")]
        a.max_steps = max(a.max_steps, cfg.max_steps)  # the level's timeout: its slowest demo + 100 steps
    bad = [kv for kv in a.sim if not kv.startswith("sim.") or "=" not in kv]
    if bad:
        p.error(f"--sim {' '.join(bad)}: each must be sim.KEY=VALUE")
    sim_settings += a.sim
    if "demos" in a.stages:
        _run([*cfgdp, "demos", "--config", a.config, "--data", a.data, "-n", str(a.demos), "--no-progress",
              *sim_settings], out / "logs" / "demos.log")

    if "train" in a.stages:
        jobs = [(pol, s) for s in a.seeds for pol in POLICIES if pol in {"cfgdp", *a.policies}]
        with ThreadPoolExecutor(a.parallel) as ex:
            list(ex.map(lambda j: _run([*cfgdp, "train", "--config", a.config, "--data", a.data, "--seed", str(j[1]),
                                        "--run", str(run(*j)), "--no-progress", *POLICIES[j[0]], *sim_settings, *a.overrides],
                                       out / "logs" / f"train-{j[0]}-seed{j[1]}.log"), jobs))

    def study_and_clock(s: int) -> None:
        study = run("cfgdp", s) / "lambda_study_e2"
        if "study" in a.stages:
            _run([*cfgdp, "lambda-study", "--run", str(run("cfgdp", s)), "--data", a.data, "--out", str(study),
                  "--taus", "1", "--lambda-max", "1.1", "1.5", "--episodes", str(a.study_episodes or a.episodes),
                  "--max-steps", str(a.max_steps), "--no-progress"], out / "logs" / f"study-seed{s}.log")
        if "clock" in a.stages:
            extra = [arg for pol, flag in (("dp", "--dp"), ("cfgdp-nocfg", "--nocfg"), ("act-step", "--act-step"))
                     if pol in a.policies for arg in (flag, str(run(pol, s)))]
            _run([py, "experiments/clock_e2.py", "--cfgdp", str(run("cfgdp", s)), *extra,
                  "--study", str(study), "--out", str(out / f"clock_seed{s}"),
                  "--unperturbed" if a.level is not None else "--grid",
                  "--episodes", str(a.episodes), "--max-steps", str(a.max_steps)],
                 out / "logs" / f"clock-seed{s}.log")

    with ThreadPoolExecutor(len(a.seeds)) as ex:
        list(ex.map(study_and_clock, a.seeds))
    print("done", flush=True)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
