"""Wall time of `cfgdp train` with a preset (default `cpu`) and whether validation loss falls.

    .venv/bin/python experiments/bench_train.py [--data data/screw] [--policy cfgdp]
        [--config cpu] [--run runs/bench/train-cpu] [key=value ...]
    .venv/bin/python experiments/bench_train.py --synthetic data/synthetic   # no demos yet

Runs the real command (`python -m cfgdp_jax.cli train ...`) in a fresh run directory and
reports wall time, process CPU time, steps/s and the validation losses from metrics.jsonl, as
JSON (printed and written to <run>/bench_train.json). With --synthetic DIR it first writes
200 synthetic episodes (64x64 JPEG, ~150 steps, smooth joint paths drawn in the images) to DIR
when DIR has none: a stand-in with the demos' sizes, for timing only.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cfgdp_jax.data.mcap_io import write_episode
from cfgdp_jax.data.synthetic import synthetic_episode


def write_synthetic(directory: Path, n: int = 200) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    if list(directory.glob("episode_*.mcap")):
        return
    rng = np.random.default_rng(0)
    val = set(rng.permutation(n)[: n // 5].tolist())
    for i in range(n):
        length = int(np.random.default_rng(i).integers(140, 170))
        write_episode(directory / f"episode_{i:04d}.mcap",
                      synthetic_episode(length, 64, 64, seed=i, split="val" if i in val else "train", pattern="square"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="data/screw")
    p.add_argument("--synthetic", default=None, help="write / use synthetic episodes in this directory")
    p.add_argument("--policy", default="cfgdp")
    p.add_argument("--config", default="cpu")
    p.add_argument("--run", default=None)
    p.add_argument("--keep", action="store_true", help="resume an existing run directory instead of starting fresh")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("overrides", nargs="*")
    a = p.parse_args(argv)
    data = Path(a.synthetic or a.data)
    if a.synthetic:
        write_synthetic(data)
    run = Path(a.run or f"runs/bench/train-{a.policy}-{a.config}")
    if run.exists() and not a.keep:
        shutil.rmtree(run)
    cmd = [sys.executable, "-m", "cfgdp_jax.cli", "train", "--policy", a.policy, "--config", a.config,
           "--data", str(data), "--run", str(run), "--seed", "0", *(["--no-progress"] if a.no_progress else []), *a.overrides]
    t0 = time.time()
    code = subprocess.call(cmd)
    wall = time.time() - t0
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()] if (run / "metrics.jsonl").exists() else []
    val = [(r["step"], r["val_loss"], r.get("val_action_mse")) for r in rows if "val_loss" in r]
    tr = [(r["step"], r["loss"]) for r in rows if "loss" in r]
    loop_s = rows[-1]["time"] if rows else None
    res = {"command": " ".join(cmd), "exit_code": code, "wall_s": round(wall, 1),
           "cpu_s": round(ru.ru_utime + ru.ru_stime, 1), "train_loop_s": loop_s,
           "steps": tr[-1][0] if tr else 0, "first_loss": tr[0][1] if tr else None,
           "last_loss": tr[-1][1] if tr else None, "val": val,
           "val_falls": bool(len(val) >= 2 and val[-1][1] < val[0][1]),
           "loadavg_1min_at_end": round(os.getloadavg()[0], 2), "data": str(data)}
    print(json.dumps(res, indent=2))
    if run.exists():
        (run / "bench_train.json").write_text(json.dumps(res, indent=2) + "\n")
    return code


if __name__ == "__main__":
    sys.exit(main())
