# cfgdp_jax: every target depends on the environment (.venv), and the ones that read demos on
# the demos (written first if the default DATA has none), so a fresh clone needs only `make
# paper` (the main job) and `make test`.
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
# Runs are named after their data too (runs/cfgdp-cpu-robot-seed0 for DATA=data/robot), except
# for a preset's default data (data/screw, data/screw-tiny), whose runs keep the names of `cfgdp
# paper` and the docs; `cfgdp train` without --run names them the same way (cli.default_run_dir).
DATA_NAME = $(notdir $(patsubst %/,%,$(DATA)))
RUN ?= runs/$(POLICY)-$(CONFIG)$(if $(filter screw screw-tiny,$(DATA_NAME)),,-$(DATA_NAME))-seed$(SEED)
ARGS ?=

# XLA_FLAGS (MJX on the CPU is ~30x faster without XLA's fusion emitters, DESIGN section 2),
# MUJOCO_GL=egl and the compilation cache are set by the code itself (cfgdp_jax/runtime.py), so
# that `cfgdp` and the tests behave the same with or without make; a value in the environment
# wins there.

.PHONY: setup check-system test demos bench bench-sim train clean-venv help eval ablate-lambda lambda-study entropy probe paper import export serve video

help:
	@echo "make setup | check-system | test | demos | import | export | train | eval | video | ablate-lambda | lambda-study | entropy | probe | paper | bench | bench-sim | serve | clean-venv  (see docs/usage.md)"

# The system packages pip cannot install (EGL / GL / GLES loaders, Mesa's software driver, python3's
# venv module): checked before .venv is built; prints the apt line and stops (exit 2) when one is missing.
check-system:
	@PYTHON=$(PYTHON) bash tools/check_system.sh

$(VENV)/.installed: pyproject.toml | check-system
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --no-compile -e '.[dev]'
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

# The demos a target reads: written by `cfgdp demos` when DATA has no dataset.json yet, for the
# default DATA only. Any other DATA without one (a typo, an import that wrote nothing) stops here
# with one line, writing nothing: `make demos DATA=...` or `make import ...` fill it.
ifneq ($(filter data/screw data/screw/ data/screw-tiny data/screw-tiny/,$(DATA)),)
$(DATA)/dataset.json: | setup
	$(CFGDP) demos --config $(CONFIG) --data $(DATA)
else
$(DATA)/dataset.json:
	$(error $(DATA) has no dataset.json: run make demos or make import)
endif

# A robot's recordings (INPUT: a directory of ROS 2 bags or a LeRobot dataset; MAPPING: the
# mapping file, docs/data.md) -> episode files + dataset.json in DATA.
INPUT ?=
MAPPING ?=
import: setup
	@test -n "$(INPUT)" -a -n "$(MAPPING)" || { echo "make import needs INPUT=<bags or LeRobot dir> MAPPING=<mapping.toml> DATA=<new dir>"; exit 2; }
	$(CFGDP) import --config $(CONFIG) --input $(INPUT) --mapping $(MAPPING) --data $(DATA) $(ARGS)

# Episode files of DATA (demos, or RUN/eval rollouts) -> OUT: one ROS 2 bag each (MCAP storage),
# or FORMAT=lerobot: one LeRobot v3.0 dataset (parquet + mp4).
FORMAT ?= rosbag2
OUT ?= $(DATA)-$(FORMAT)
export: setup
	$(CFGDP) export --format $(FORMAT) --data $(DATA) --out $(OUT) $(ARGS)

bench-sim: setup
	$(CFGDP) bench --config $(CONFIG) --only sim $(ARGS)

# The benchmarks of this machine (warm-up, repeats, p50/p99): JSON + table under runs/bench/,
# kept in docs/bench/ and the table of docs/benchmarks.md rebuilt from every kept result.
bench: setup
	$(CFGDP) bench --config $(CONFIG) --record docs/bench --readme docs/benchmarks.md $(ARGS)

train: $(DATA)/dataset.json setup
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
# or any directory of rollout MCAPs as RUN) -> RUN/video/; ARGS="--seeds 30000000 --camera both".
video: setup
	$(CFGDP) video $(RUN) $(ARGS)

ablate-lambda: $(DATA)/dataset.json setup
	$(CFGDP) ablate-lambda --run $(RUN) --data $(DATA) $(ARGS)

# The paper's lambda schedule over its grid (S_t0 x tau x lambda_max, normalised, constant) in
# closed loop on the SELECTION initial conditions, and by validation MSE -> RUN/lambda_study/.
lambda-study: $(DATA)/dataset.json setup
	$(CFGDP) lambda-study --run $(RUN) --data $(DATA) $(ARGS)

# Linear probes of what the observations of DATA alias (stroke 1 vs 2, pre-grasp vs post-release).
probe: $(DATA)/dataset.json setup
	$(CFGDP) probe --data $(DATA) $(ARGS)

ENTROPY_RUNS ?= runs/cfgdp-nocfg-$(CONFIG)-seed$(SEED) runs/cfgdp-nostep-$(CONFIG)-seed$(SEED) runs/cfgdp-$(CONFIG)-seed$(SEED)
entropy: $(DATA)/dataset.json setup
	$(CFGDP) entropy --runs $(ENTROPY_RUNS) --data $(DATA) --out runs/entropy-$(CONFIG)-seed$(SEED) $(ARGS)

# QUICK=1: the shortest job that shows Table I's effect (dp and cfgdp, a 14-setting lambda study,
# 100 test rollouts a row) -> reports/CONFIG-quick/; its trainings are the whole paper's.
QUICK ?=
paper: $(DATA)/dataset.json setup
	$(CFGDP) paper --config $(CONFIG) --seeds $(SEEDS) --data $(DATA) $(if $(filter command line environment,$(origin EPISODES)),--episodes $(EPISODES)) $(if $(filter-out 0,$(QUICK)),--quick) $(ARGS)
