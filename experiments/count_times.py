"""When each cycle is counted, in closed-loop rollouts against the demos: does the policy keep
the demos' clock?

    python experiments/count_times.py --data data/press --evals runs/cfgdp-cpu-press-seed0/eval_quick ... \
        --out docs/results/press_count_times_cpu_seed0.json

For the demos (the dataset's episodes) and each evaluation directory (its traces.npz): the S_t
at which cycle k is counted (mean, min, max, how many rollouts reach it), and the rollouts'
final counts. A policy that reads S_t decides "again or stop" by the demos' clock; where its
own cycles run late, S_t runs ahead of the task as in the clock perturbations (E2).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from cfgdp_jax import runtime

runtime.setup_environment()

from cfgdp_jax import fileio  # noqa: E402
from cfgdp_jax.data.dataset import load_dataset  # noqa: E402


def count_times(cycles: list[np.ndarray], K: int) -> dict:
    out = {}
    for k in range(1, K + 2):
        ts = np.array([int(np.argmax(c >= k)) for c in cycles if (c >= k).any()])
        out[str(k)] = ({"mean": float(ts.mean()), "min": int(ts.min()), "max": int(ts.max()), "n": int(ts.size)}
                       if ts.size else {"n": 0})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--evals", nargs="+", required=True, help="evaluation directories (traces.npz)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    ds = load_dataset(a.data)
    K = int(ds.meta[0]["required_cycles"]) if getattr(ds, "meta", None) else int(ds.cycles.max())
    demos = [ds.cycles[ds.episode_slice(e)] for e in range(ds.num_episodes)]
    res = {"K": K, "demos": count_times(demos, K), "evals": {}}
    print(f"demos ({len(demos)}): " + "; ".join(f"cycle {k} at {v['mean']:.1f} [{v['min']}, {v['max']}]"
                                            for k, v in res["demos"].items() if v["n"]))
    for d in a.evals:
        t = np.load(Path(d) / "traces.npz")
        c, done = t["cycles"], t["done"]
        end = [int(np.argmax(x)) if x.any() else len(x) - 1 for x in done]
        final = np.bincount([int(c[i, e]) for i, e in enumerate(end)], minlength=K + 2)
        cyc = [c[i, :e + 1] for i, e in enumerate(end)]
        res["evals"][d] = {"count_times": count_times(cyc, K), "final_counts": final.tolist()}
        print(f"{d}: " + "; ".join(f"cycle {k} at {v['mean']:.1f} [{v['min']}, {v['max']}] (n={v['n']})"
                                   for k, v in res["evals"][d]["count_times"].items() if v["n"])
              + f"; final counts {final.tolist()}")
    if a.out:
        fileio.write_json_atomic(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
