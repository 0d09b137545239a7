# cfgdp_jax: every target depends on the environment (.venv), and the ones that read demos on
# the demos (written first if DATA has none), so a fresh clone needs only `make paper` (the main
# job) and `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
CFGDP := $(VENV)/bin/cfgdp

POLICY ?= cfgdp
CONFIG ?= cpu
# the tiny preset's smoke-test demos (20 episodes, a 20 s timeout) stay apart from the default ones
DATA ?= $(if $(filter tiny,$(CONFIG)),data/screw-tiny,data/screw)
SEED ?= 0
SEEDS ?= 1
RUN ?= runs/$(POLICY)-$(CONFIG)-seed$(SEED)
ARGS ?=

# XLA_FLAGS (MJX on the CPU is ~30x faster without XLA's fusion emitters, DESIGN section 2),
# MUJOCO_GL=egl and the compilation cache are set by the code itself (cfgdp_jax/runtime.py), so
# that `cfgdp` and the tests behave the same with or without make; a value in the environment
# wins there.

.PHONY: setup test demos bench bench-sim train clean-venv help eval ablate-lambda lambda-study entropy probe paper import export serve video

help:
	@echo "make setup | test | demos | import | export | train | eval | video | ablate-lambda | lambda-study | entropy | probe | paper | bench | bench-sim | serve  (see README.md)"

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e '.[dev]'
	touch $@

# GPU=1 (CUDA 12, NVIDIA driver >= 525) or GPU=cuda13 (driver >= 580): also install JAX's CUDA
# plugin at the pinned JAX version (pip's nvidia-* wheels, no system CUDA needed); JAX then runs
# the MJX physics and the policies on the GPU by itself, rendering stays EGL.
GPU ?=
JAX_VERSION := $(shell sed -n 's/.*"jax==\([0-9.]*\)".*/\1/p' pyproject.toml)
JAX_CUDA := $(if $(GPU),$(if $(filter 1 cuda12,$(GPU)),cuda12,$(if $(filter cuda13,$(GPU)),cuda13,$(error GPU=$(GPU): use GPU=1 (CUDA 12) or GPU=cuda13))))

$(VENV)/.installed-$(JAX_CUDA): $(VENV)/.installed
	$(VENV)/bin/pip install -q "jax[$(JAX_CUDA)]==$(JAX_VERSION)"
	$(PY) -c "import jax; d = jax.devices(); print('JAX devices:', d); assert d[0].platform == 'gpu', 'no GPU visible to JAX'"
	touch $@

setup: $(VENV)/.installed $(if $(JAX_CUDA),$(VENV)/.installed-$(JAX_CUDA))

test: setup
	$(PY) -m pytest -q tests

demos: setup
	$(CFGDP) demos --config $(CONFIG) --data $(DATA) $(ARGS)

# The demos a target reads: written by `cfgdp demos` when DATA has no dataset.json yet.
$(DATA)/dataset.json: | setup
	$(CFGDP) demos --config $(CONFIG) --data $(DATA)

# A robot's recordings (INPUT: a directory of ROS 2 bags or a LeRobot dataset; MAPPING: the
# mapping file, docs/data.md) -> episode files + dataset.json in DATA.
INPUT ?=
MAPPING ?=
import: setup
	@test -n "$(INPUT)" -a -n "$(MAPPING)" || { echo "make import needs INPUT=<bags or LeRobot dir> MAPPING=<mapping.toml> DATA=<new dir>"; exit 2; }
	$(CFGDP) import --config $(CONFIG) --input $(INPUT) --mapping $(MAPPING) --data $(DATA) $(ARGS)

# Episode files of DATA (demos, or RUN/eval rollouts) -> one ROS 2 bag each (MCAP storage) in OUT.
OUT ?= $(DATA)-rosbag2
export: setup
	$(CFGDP) export --format rosbag2 --data $(DATA) --out $(OUT) $(ARGS)

bench-sim: setup
	$(CFGDP) bench --config $(CONFIG) --only sim $(ARGS)

# The benchmarks of this machine (warm-up, repeats, p50/p99): JSON + table under runs/bench/,
# kept in docs/bench/ and the README's table rebuilt from every kept result.
bench: setup
	$(CFGDP) bench --config $(CONFIG) --record docs/bench --readme README.md $(ARGS)

train: setup $(DATA)/dataset.json
	$(CFGDP) train --policy $(POLICY) --config $(CONFIG) --data $(DATA) --run $(RUN) --seed $(SEED) $(ARGS)

clean-venv:
	rm -rf $(VENV)

# A trained run behind a websocket + msgpack server for robots (docs/serving.md); localhost only
# unless ARGS="--host 0.0.0.0 --token ..." says otherwise.
PORT ?= 8765
serve: setup
	$(CFGDP) serve --run $(RUN) --port $(PORT) $(ARGS)

EPISODES ?= 100
eval: setup
	$(CFGDP) eval --run $(RUN) --episodes $(EPISODES) $(ARGS)

# Presentation films (third-person, 640x360, overlays) of RUN's recorded rollouts (RUN/eval*/*.mcap,
# or any directory of rollout MCAPs as RUN) -> RUN/video/; ARGS="--seeds 10000000 --camera both".
video: setup
	$(CFGDP) video $(RUN) $(ARGS)

ablate-lambda: setup $(DATA)/dataset.json
	$(CFGDP) ablate-lambda --run $(RUN) --data $(DATA) $(ARGS)

# The paper's lambda schedule over its grid (S_t0 x tau x lambda_max, normalised, constant) in
# closed loop on the SELECTION initial conditions, and by validation MSE -> RUN/lambda_study/.
lambda-study: setup $(DATA)/dataset.json
	$(CFGDP) lambda-study --run $(RUN) --data $(DATA) $(ARGS)

# Linear probes of what the observations of DATA alias (stroke 1 vs 2, pre-grasp vs post-release).
probe: setup $(DATA)/dataset.json
	$(CFGDP) probe --data $(DATA) $(ARGS)

ENTROPY_RUNS ?= runs/cfgdp-nocfg-$(CONFIG)-seed$(SEED) runs/cfgdp-nostep-$(CONFIG)-seed$(SEED) runs/cfgdp-$(CONFIG)-seed$(SEED)
entropy: setup $(DATA)/dataset.json
	$(CFGDP) entropy --runs $(ENTROPY_RUNS) --data $(DATA) --out runs/entropy-$(CONFIG)-seed$(SEED) $(ARGS)

# QUICK=1: the shortest job that shows Table I's effect (dp and cfgdp, a 14-setting lambda study,
# 100 test rollouts a row) -> reports/CONFIG-quick/; its trainings are the whole paper's.
QUICK ?=
paper: setup $(DATA)/dataset.json
	$(CFGDP) paper --config $(CONFIG) --seeds $(SEEDS) --data $(DATA) $(if $(filter command line environment,$(origin EPISODES)),--episodes $(EPISODES)) $(if $(filter-out 0,$(QUICK)),--quick) $(ARGS)
