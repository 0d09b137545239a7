"""Train a grid of runs side by side on one machine, each evaluated as soon as it finishes.

    python experiments/run_grid.py experiments/grids/act_variants.json --pack /tmp/grid.tgz

A small policy (the `cpu` preset: ~1 M parameters, batch 32) leaves a GPU mostly idle: one
training is bound by the host's dispatch, so several trainings side by side cost little more
wall time than one (on one NVIDIA H200, four `cpu`-preset trainings of 24,000 steps took ~300 s
each, one alone 279 s). The spec (JSON) names the preset, the demos to write first and the
jobs; every job is `cfgdp train` then its `cfgdp eval`s, as a user would type them:

    {"config": "cpu", "parallel": 6, "deadline_s": 560,
     "demos": [{"data": "data/screw"}, {"data": "data/screw-control", "args": ["sim.cycles=1", "sim.final_return=false"]}],
     "jobs": [{"run": "act-to2-cpu-seed0", "policy": "act", "data": "data/screw", "seed": 0,
               "args": ["policy.obs_horizon=2"],
               "evals": [{"out": "sel_te", "args": ["--set", "selection", "--episodes", "100"]}],
               "export": true}]}

Runs go to `runs/<run>`, evaluations to `runs/<run>/<out>`. Logs of every command go to
`--logs` (default /tmp/run_grid); `--pack FILE` writes, every 20 s and at the end, a
tarball of the logs and of each run's small files (config, metrics, evaluation metrics and
tables), replaced atomically, so a run stopped from outside still leaves its results behind.
`"export": true` also writes `FILE`'s directory / `ckpt_<run>.tgz` as soon as the training
ends (before its evaluations): the run's newest checkpoint as an inference-only copy (EMA
parameters, `checkpoint.export_inference`) with its config and normaliser, which `cfgdp eval`
reads like the full run; and, after the evaluations, `evals_<run>.tgz` with every file of
them (the evaluations use `cfgdp eval`'s own settings, so `cfgdp paper` reuses them). `deadline_s`: no command
runs past that many seconds after the start (trainings resume from their last checkpoint when
the grid is run again).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tarfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from cfgdp_jax.runtime import setup_environment

setup_environment()

from cfgdp_jax import checkpoint, fileio  # noqa: E402  (after the environment is set)

SMALL_FILES = ("config.json", "metrics.jsonl", "normalizer.json", "metrics.json", "table.md", "study.json")


class Grid:
    def __init__(self, spec: dict, logs: Path, pack: Path | None):
        self.spec, self.logs, self.pack_path = spec, logs, pack
        self.t0 = time.time()
        self.deadline = self.t0 + float(spec.get("deadline_s", 1e9))
        self.lock = threading.Lock()
        logs.mkdir(parents=True, exist_ok=True)

    def say(self, msg: str) -> None:
        line = f"[{time.time() - self.t0:7.1f} s] {msg}"
        print(line, flush=True)
        with self.lock, open(self.logs / "grid.log", "a") as f:
            f.write(line + "\n")

    def cfgdp(self, name: str, args: list[str]) -> int | str:
        """One `cfgdp` command, its output in logs/<name>.log; stopped at the deadline."""
        t = time.time()
        with open(self.logs / f"{name}.log", "w") as f:
            try:
                rc = subprocess.run([sys.executable, "-m", "cfgdp_jax.cli", *args], stdout=f,
                                    stderr=subprocess.STDOUT, timeout=max(1.0, self.deadline - t)).returncode
            except subprocess.TimeoutExpired:
                rc = "deadline"
        self.say(f"{name}: exit {rc} after {time.time() - t:.0f} s")
        return rc

    def pack(self) -> None:
        if self.pack_path is None:
            return
        with fileio.atomic_path(self.pack_path, suffix=".tgz") as tmp, tarfile.open(tmp, "w:gz") as tf:
            tf.add(self.logs, arcname="logs")
            for job in self.spec["jobs"]:
                rd = Path("runs") / job["run"]
                for p in sorted(rd.rglob("*")) if rd.is_dir() else ():
                    if p.is_file() and p.name in SMALL_FILES:
                        tf.add(p, arcname=str(p))

    def export(self, run: str) -> None:
        rd = Path("runs") / run
        src = checkpoint.latest_checkpoint(rd / "checkpoints")
        if src is None or self.pack_path is None:
            return
        stage = self.logs.with_name(self.logs.name + "-export") / run  # not packed with the logs
        checkpoint.export_inference(src, stage / "checkpoints" / src.name)
        dst = self.pack_path.parent / f"ckpt_{run}.tgz"
        with fileio.atomic_path(dst, suffix=".tgz") as tmp, tarfile.open(tmp, "w:gz") as tf:
            tf.add(stage / "checkpoints" / src.name, arcname=f"runs/{run}/checkpoints/{src.name}")
            for p in sorted(rd.iterdir()):
                if p.is_file():
                    tf.add(p, arcname=str(p))
        self.say(f"exported {run}: {dst.stat().st_size / 1e6:.1f} MB")

    def pack_evals(self, run: str, outs: list[str]) -> None:
        """runs/<run>/<out>/ of each evaluation, every file (traces and recordings included, so
        that `cfgdp paper` finds them complete), as evals_<run>.tgz beside the pack."""
        if self.pack_path is None:
            return
        dst = self.pack_path.parent / f"evals_{run}.tgz"
        with fileio.atomic_path(dst, suffix=".tgz") as tmp, tarfile.open(tmp, "w:gz") as tf:
            for out in outs:
                d = Path("runs") / run / out
                for p in sorted(d.iterdir()) if d.is_dir() else ():
                    if p.is_file():
                        tf.add(p, arcname=str(p))
        self.say(f"packed the evaluations of {run}: {dst.stat().st_size / 1e6:.1f} MB")

    def job(self, job: dict) -> None:
        run = job["run"]
        rc = self.cfgdp(f"train_{run}", ["train", "--policy", job["policy"], "--config", self.spec["config"],
                                          "--data", job["data"], "--run", f"runs/{run}",
                                          "--seed", str(job.get("seed", 0)), *job.get("args", [])])
        if rc != 0:
            return
        if job.get("export"):  # before the evaluations, so that a deadline during them still leaves it
            self.export(run)
        for ev in job.get("evals", []):
            # the evaluation settings of `cfgdp eval` / `cfgdp paper` (3 recorded rollouts included),
            # so that `cfgdp paper` reuses the result instead of refusing a directory of other settings
            self.cfgdp(f"eval_{run}_{ev['out']}", ["eval", "--run", f"runs/{run}", "--out", f"runs/{run}/{ev['out']}",
                                                    "--no-progress", *ev["args"]])
        if job.get("export") and job.get("evals"):
            self.pack_evals(run, [ev["out"] for ev in job["evals"]])

    def run(self) -> None:
        stop = threading.Event()

        def packer():
            while not stop.wait(20):
                self.pack()

        threading.Thread(target=packer, daemon=True).start()
        with ThreadPoolExecutor(max(1, len(self.spec.get("demos", [])))) as ex:
            list(ex.map(lambda d: self.cfgdp(f"demos_{Path(d['data']).name}",
                                             ["demos", "--config", self.spec["config"], "--data", d["data"],
                                              *d.get("args", [])]), self.spec.get("demos", [])))
        with ThreadPoolExecutor(int(self.spec.get("parallel", 4))) as ex:
            list(ex.map(self.job, self.spec["jobs"]))
        stop.set()
        self.pack()
        self.say("grid done")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("spec", help="the grid (JSON)")
    p.add_argument("--logs", default="/tmp/run_grid", help="directory of the commands' logs")
    p.add_argument("--pack", default=None, help="tarball of logs and results, rewritten every 20 s")
    args = p.parse_args(argv)
    try:
        spec = json.loads(Path(args.spec).read_text())
    except (OSError, json.JSONDecodeError) as e:
        print(f"{args.spec}: {e}", file=sys.stderr)
        return 2
    missing = [k for k in ("config", "jobs") if k not in spec]
    bad = [j.get("run", "?") for j in spec.get("jobs", []) if not {"run", "policy", "data"} <= set(j)]
    if missing or bad:
        print(f"{args.spec}: needs {missing or ''} {'jobs without run/policy/data: ' + ', '.join(bad) if bad else ''}",
              file=sys.stderr)
        return 2
    Grid(spec, Path(args.logs), Path(args.pack) if args.pack else None).run()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
