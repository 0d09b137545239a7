"""How much a step-conditioned run's predicted chunk depends on S_t, on its own validation windows.

    python experiments/act_step_sensitivity.py --run runs/act-step-cpu-seed0:data/screw \
        --run runs/e1-high-k2/act-step-seed0:data/e1-high-k2 --run runs/e1-high-k4/act-step-seed0:data/e1-high-k4 \
        --run runs/e1-mid-k4/act-step-seed0:data/e1-mid-k4 --run runs/cfgdp-nocfg-cpu-seed0:data/screw \
        --run runs/e1-high-k2/cfgdp-nocfg-seed0:data/e1-high-k2 --shift 32 --out docs/results/act_step_sensitivity_cpu.json

Per run: the validation windows of its data (ablate_lambda.validation_windows, evenly spaced),
the chunk predicted with the true S_t, with S_t shifted by +-SHIFT steps (about a cycle of the
screwing task) and with S_t shuffled across the windows; the same sampling key in every case,
so a policy that ignores S_t predicts the same chunk. Reports the MSE to the demos' chunk (in
normalised action units) under each, and the mean squared change of the chunk that each
S_t change causes. A diffusion run (cfgdp-nocfg) is the reference: its step embedding reads
S_t through sinusoidal features, ACT's step token through one linear projection of S_t / s_scale.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cfgdp_jax import runtime

runtime.setup_environment()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cfgdp_jax import fileio  # noqa: E402
from cfgdp_jax.data.dataset import load_dataset  # noqa: E402
from cfgdp_jax.evaluation.ablate_lambda import validation_windows  # noqa: E402
from cfgdp_jax.policies.api import load_run  # noqa: E402


def sensitivity(run, dataset, shift: float, max_windows: int, seed: int = 0) -> dict:
    obs, target = validation_windows(run, dataset, max_windows=max_windows)
    key = jax.random.PRNGKey(seed)
    sample = jax.jit(lambda params, o: run.policy.sample(params, o, key, run.guidance)[0])  # one compile
    t = obs["timestep"]
    perm = np.random.default_rng(seed).permutation(t.shape[0])
    variants = {"true": t, f"+{shift:g}": t + shift, f"-{shift:g}": jnp.maximum(t - shift, 0), "shuffled": t[perm]}
    preds = {k: np.asarray(sample(run.params, {**obs, "timestep": v}), np.float64) for k, v in variants.items()}
    mse = {k: float(np.mean((p - target) ** 2)) for k, p in preds.items()}
    change = {k: float(np.mean((p - preds["true"]) ** 2)) for k, p in preds.items() if k != "true"}
    return {"windows": int(target.shape[0]), "s_scale": float(run.spec.s_scale), "mse_to_demos": mse,
            "chunk_change_vs_true": change, "target_variance": float(np.var(target))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", action="append", required=True, help="RUN:DATA (the run and the demos it was trained on)")
    p.add_argument("--shift", type=float, default=32.0, help="the S_t shift (control steps)")
    p.add_argument("--max-windows", type=int, default=512)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    out = {}
    for spec in a.run:
        run_dir, sep, data = spec.partition(":")
        if not sep:
            raise SystemExit(f"act_step_sensitivity: --run {spec!r}: expected RUN:DATA")
        run = load_run(run_dir)
        r = sensitivity(run, load_dataset(data), a.shift, a.max_windows)
        out[run_dir] = {"data": data, "policy": run.cfg.policy.name, **r}
        print(f"{run_dir} ({run.cfg.policy.name}, s_scale {r['s_scale']:g}): MSE to the demos "
              + ", ".join(f"{k} {v:.4f}" for k, v in r["mse_to_demos"].items())
              + "; chunk change " + ", ".join(f"{k} {v:.4f}" for k, v in r["chunk_change_vs_true"].items()), flush=True)
    fileio.write_json_atomic(Path(a.out), {"about": __doc__.split("\n")[0], "shift": a.shift, "runs": out})
    return 0


if __name__ == "__main__":
    sys.exit(main())
