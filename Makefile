# Every target installs what it needs into a project-local .venv, through a stamp file that is
# rebuilt whenever pyproject.toml or the constraints (the exact versions CI tested) change.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
VIZ    := $(VENV)/.installed-viz
PEERS  := $(VENV)/.installed-peers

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

.PHONY: install test test-fast exp sweep tables bench bench-peers install-gpu tensorboard lab lint format notebooks lock clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e ".[dev,sweep]"
	@touch $@

# Our whole command against Stable-Baselines3's PPO (an extra that only this target installs).
$(PEERS): $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e ".[dev,sweep,peers]"
	@touch $@

bench-peers: $(PEERS)
	$(PY) -m experiments.bench.peers

# jax's CUDA plugin, on a machine with an NVIDIA GPU and driver (jax then runs there by itself).
install-gpu: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e ".[dev,sweep,gpu]"
	$(PY) -c "import jax; print('jax devices:', jax.devices())"

# The front ends (TensorBoard, JupyterLab): an extra that only these two targets install.
$(VIZ): $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e ".[dev,sweep,viz]"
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
	/tmp/vrbfn_lock/bin/pip install -q -e ".[dev,sweep,viz,peers]"
	/tmp/vrbfn_lock/bin/pip freeze --exclude-editable | grep -v '^-e' \
	    | sed -E 's|^torch @ .*/torch-([^-]+)-.*|torch==\1|; s|%2B|+|' > constraints.txt
	rm -rf /tmp/vrbfn_lock

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
