#!/usr/bin/env bash
# `cfgdp bench` on a GPU machine without network access: installs the wheels in .whl/ (mujoco,
# mujoco-mjx, mcap, ...) and, with the .deb files in .gl/, the EGL loaders for MuJoCo's renderer on
# the NVIDIA driver (experiments/device_env.sh), then runs the benchmark with the given arguments;
# results under OUT_DIR.
#
#   bash experiments/device_perf.sh OUT_DIR --config paper --only peaks,policy,train
#   bash experiments/device_perf.sh OUT_DIR --config cpu --only sim,rollouts --envs 1024 4096 16384
# NO_WHEELS=1 PYTHON=.venv/bin/python: a dry run on this machine. TIMEOUT=seconds: see below.
set -u
OUT_DIR=${1:?usage: device_perf.sh OUT_DIR [cfgdp bench arguments ...]}
shift
mkdir -p "$OUT_DIR"
source "$(dirname "$0")/device_env.sh" > "$OUT_DIR/gpu.txt" || exit 1
cat "$OUT_DIR/gpu.txt"
# TIMEOUT (s): stop this benchmark (not only the shell) after that long; what it measured so far
# is already in OUT_DIR (the results are rewritten after every measure).
timeout -k 5 "${TIMEOUT:-590}" $PY -m cfgdp_jax.cli bench --out "$OUT_DIR" "$@" 2>&1 | grep -v -i -E "warp|^\s*$"
