# Every target installs what it needs into a project-local .venv, through a stamp file that is
# rebuilt whenever pyproject.toml or the constraints (the exact versions CI tested) change.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
VIZ    := $(VENV)/.installed-viz
PEERS  := $(VENV)/.installed-peers
SF_VENV := .venv-sf
# What the targets below need of pyproject.toml's extras (a bare `pip install .` is the core,
# the extractor and the learner alone).
EXTRAS := envs,train,tables,sweep,dev

ENV           ?= hgs
SEED          ?= 0
METHOD        ?= vrbfn
STEPS         ?= 1000000
EVAL_EPISODES ?= 1000
RUNS          ?= runs
ACTORS        ?= 0
TILE          ?= 0
PRUNE         ?= 0
REGENERATE    ?= 0
# A run variant lives in <method>-<label>/; dark fields pruned or redrawn name their own.
LABEL         ?= $(if $(filter-out 0,$(PRUNE)),prune$(PRUNE))$(if $(filter-out 0,$(REGENERATE)),regenerate$(REGENERATE))

ENVS          ?= $(ENV)
METHODS       ?= $(METHOD)
SEEDS         ?= $(SEED)
CPUS_PER_CELL ?= 2

# Every result records the command line as typed (vrbfn_jax/record.py reads it from here).
export VRBFN_COMMAND := $(strip make $(MAKECMDGOALS) $(MAKEOVERRIDES))

.PHONY: install check-wheel native-venv native native-bench check-native test test-fast exp sweep tables bench bench-peers install-gpu tensorboard lab lint format notebooks lock clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e ".[$(EXTRAS)]"
	@touch $@

# The wheel as a user installs it: built, installed with no extras into a fresh venv, where the
# README's extractor examples and a jitted gradient run from a folder outside the checkout (CI).
check-wheel: $(STAMP)
	@set -e; d=$$(mktemp -d); trap 'rm -rf "$$d"' EXIT; \
	$(PY) -m pip wheel -q --no-deps -w "$$d" . ; \
	$(PYTHON) -m venv "$$d/venv"; \
	"$$d/venv/bin/pip" install -q -c constraints.txt "$$d"/vrbfn_jax-*.whl; \
	cd "$$d" && venv/bin/python "$(CURDIR)/tests/wheel_check.py" "$(CURDIR)/README.md"

# experiments/jax_native.py's venv: the core wheel of this checkout, gymnax and six, never .venv
# (gymnax 1.0.1 wants gymnasium < 1.4; constraints.txt's other pins hold). Rebuilt when the
# package's code changes, so the agent always imports this checkout's extractor.
NATIVE      := .venv-native
NATIVE_PINS := gymnax==1.0.1 six==1.17.0 gymnasium==1.3.0
GAME        ?= breakout
ENCODER     ?= vrbfn
NSEEDS      ?= 3
NATIVE_STEPS ?= 250000
$(NATIVE)/.installed: pyproject.toml constraints.txt $(wildcard vrbfn_jax/*.py vrbfn_jax/*/*.py)
	@test -x $(NATIVE)/bin/python || $(PYTHON) -m venv $(NATIVE)
	@set -e; d=$$(mktemp -d); trap 'rm -rf "$$d"' EXIT; \
	$(NATIVE)/bin/pip wheel -q --no-deps -w "$$d" . ; \
	grep -v '^gymnasium==' constraints.txt > "$$d/constraints.txt"; \
	$(NATIVE)/bin/pip install -q -c "$$d/constraints.txt" "$$d"/vrbfn_jax-*.whl $(NATIVE_PINS); \
	$(NATIVE)/bin/pip install -q --force-reinstall --no-deps "$$d"/vrbfn_jax-*.whl
	@touch $@

native-venv: $(NATIVE)/.installed

# PPO on a MinAtar game, the whole loop compiled; NSEEDS seeds from SEED under one vmap.
native: $(NATIVE)/.installed
	$(NATIVE)/bin/python experiments/jax_native.py --game $(GAME) --encoder $(ENCODER) \
	    --seed $(SEED) --seeds $(NSEEDS) --steps $(NATIVE_STEPS) --out $(RUNS)/native

# Env steps/s of the compiled loop per encoder against host stepping (on a GPU too, as is).
native-bench: $(NATIVE)/.installed
	$(NATIVE)/bin/python experiments/jax_native.py --bench --game $(GAME) --out results/native

# CI: a few updates of each encoder; a seed repeats bit for bit, and a resumed run matches.
check-native: $(NATIVE)/.installed
	$(NATIVE)/bin/python tests/native_check.py

# Our whole command against Stable-Baselines3's PPO (an extra that only this target installs).
$(PEERS): $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e ".[$(EXTRAS),peers]"
	@touch $@

# Sample Factory, for bench-peers only: a venv of its own (it needs numpy < 2 and gymnasium < 1).
$(SF_VENV)/.installed: experiments/bench/sample_factory.txt
	@test -x $(SF_VENV)/bin/python || $(PYTHON) -m venv $(SF_VENV)
	$(SF_VENV)/bin/python -m pip install -q -r experiments/bench/sample_factory.txt
	@touch $@

# Every (task, peer, part) not yet in results/peers/, e.g. PEER_ARGS="--tasks hgs --parts throughput".
PEER_ARGS ?=
bench-peers: $(PEERS) $(SF_VENV)/.installed
	$(PY) -m experiments.bench.peers $(PEER_ARGS)

# jax's CUDA plugin, on a machine with an NVIDIA GPU and driver (jax then runs there by itself).
install-gpu: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e ".[$(EXTRAS),gpu]"
	$(PY) -c "import jax; print('jax devices:', jax.devices())"

# The front ends (TensorBoard, JupyterLab): an extra that only these two targets install.
$(VIZ): $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e ".[$(EXTRAS),viz]"
	@touch $@

tensorboard: $(VIZ)
	$(VENV)/bin/tensorboard --logdir $(RUNS)

lab: $(VIZ)
	PYTHONPATH=$(CURDIR) $(VENV)/bin/jupyter lab notebooks/ $(if $(filter 0,$(shell id -u)),--allow-root)

# The whole suite, on every core (CI and the README's command). test-fast leaves out the tests
# marked slow (more than about 10 s each), for the edit loop.
test: $(STAMP)
	$(PY) -m pytest -q -n auto --dist loadgroup

test-fast: $(STAMP)
	$(PY) -m pytest -q -n auto --dist loadgroup -m "not slow"

exp: $(STAMP)
	$(PY) -m experiments.train --env $(ENV) --seed $(SEED) --method $(METHOD) \
	    --steps $(STEPS) --eval-episodes $(EVAL_EPISODES) --runs $(RUNS) --actors $(ACTORS) \
	    --vrbfn.tile $(TILE) --vrbfn.prune $(PRUNE) --vrbfn.regenerate $(REGENERATE) \
	    --label "$(LABEL)"

# A grid of runs on Ray (a local cluster, or RAY_ADDRESS's); TRAIN_ARGS go to every cell.
sweep: $(STAMP)
	$(PY) -m experiments.sweep --envs $(ENVS) --methods $(METHODS) --seeds $(SEEDS) \
	    --steps $(STEPS) --eval-episodes $(EVAL_EPISODES) --runs $(RUNS) \
	    --cpus-per-cell $(CPUS_PER_CELL) -- $(TRAIN_ARGS)

# The paper's tables and figures from the run directories under results/ (and TABLE_ROOTS), then
# the README's result blocks from them (experiments/reports/readme.py).
tables: $(STAMP)
	$(PY) -m experiments.aggregate --roots results $(TABLE_ROOTS)
	$(PY) -m experiments.aggregate --roots results $(TABLE_ROOTS) --policy sample
	$(VENV)/bin/cog -I . -r README.md   # the README's result blocks, from the tables just made

bench: $(STAMP)
	$(PY) -m experiments.bench.extract
	$(PY) -m experiments.bench.ppo
	$(PY) -m experiments.bench.envs
	$(PY) -m experiments.bench.train
	$(PY) -m experiments.bench.methods

lint: $(STAMP)
	$(PY) -m ruff format --check .
	$(PY) -m ruff check .

format: $(STAMP)
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

notebooks: $(STAMP)
	$(PY) -m jupytext --sync notebooks/*.py
	$(PY) -m pytest -q --nbmake notebooks/activation_maps.ipynb
	$(PY) -m pytest -q tests/test_notebook.py   # trained_agent, on a tiny run it trains

# Re-resolve the newest versions allowed by pyproject.toml and pin them for CI.
lock:
	rm -rf /tmp/vrbfn_lock && $(PYTHON) -m venv /tmp/vrbfn_lock
	/tmp/vrbfn_lock/bin/pip install -q --upgrade pip
	/tmp/vrbfn_lock/bin/pip install -q -e ".[$(EXTRAS),viz,peers]"
	/tmp/vrbfn_lock/bin/pip freeze --exclude-editable | grep -v '^-e' \
	    | sed -E 's|^torch @ .*/torch-([^-]+)-.*|torch==\1|; s|%2B|+|' > constraints.txt
	rm -rf /tmp/vrbfn_lock

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
