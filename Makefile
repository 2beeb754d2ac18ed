# Two set-up commands (see README): `make run` and `make test`. Everything lives in ./.venv.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# CPU build of torch by default; for CUDA: make install TORCH_SPEC=torch TORCH_INDEX=https://download.pytorch.org/whl/cu124
# (TORCH_SPEC is one pip requirement; TORCH_INDEX, if set, is the package index torch alone is installed from).
TORCH_SPEC ?= torch==2.13.0
TORCH_INDEX ?=
TORCH_INDEX_ARG := $(if $(strip $(TORCH_INDEX)),--index-url "$(strip $(TORCH_INDEX))")
# later installs may meet the torch requirement again: let them see torch's index too, besides PyPI
TORCH_INDEX_EXTRA := $(if $(strip $(TORCH_INDEX)),--extra-index-url "$(strip $(TORCH_INDEX))")
STAMP := $(VENV)/.installed

.PHONY: install install-trajectron run results lint test test-all clean

# The Trajectron++ baseline is part of the default install: the PyPI `trajectron` package without its ancient
# pins (torch 1.4, tensorflow, ...), then its real dependencies (the `trajectron` extra), keeping our torch.
$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)" $(TORCH_INDEX_ARG)
	$(BIN)/python -m pip install -q --no-deps trajectron==0.1.3
	$(BIN)/python -m pip install -q -e ".[dev,sweep,trajectron]" "$(TORCH_SPEC)" "numpy<2" $(TORCH_INDEX_EXTRA)
	touch $(STAMP)

install: $(STAMP)

# Kept for old instructions: Trajectron++ is installed by `make install` now.
install-trajectron: $(STAMP)

# The main job on the embedded default data (the synthetic nuScenes-format world).
run: $(STAMP)
	$(BIN)/python train.py experiment=quick $(ARGS)

# Every results table of the README, from runs of this code (measured on a 2-core machine, two one-thread lanes: the equal-budget rows of Tables 3-4 up to 90 min each (over two runs: MTPP paper-sized 83-90 min, CPU-sized 17-18, CV prior 8-15; Trajectron++ 44-63, with a map 90), the main job ~10 min (~16 beside another lane), the real-scene steps (Trajectron++'s folds, fine-tuning, comparison) ~25 min, the cross-validation ~10 min and ~7 min per further seed (4), the ablations ~80 min of lane time (19 methods, 5 pre-trainings), Tables 1, 2 and 5 and the alpha and augmentation sweeps ~1 h (36 runs, 2 seeds); about 7 h of lane time in all, 3.5 h on two lanes).
# It resumes: a step that finished (its outputs/results/<step>/.step.json) is reused unless its command, the code (src/, conf/, train.py, eval.py, pyproject.toml: not the docs), the packages, the data or a step it reads changed; so it can run in parts, on several days. FRESH=1: every step again.
results: $(STAMP)
	$(BIN)/python -m mtpp.report.readme --run --tables $(if $(FRESH),--fresh) $(ARGS)

# Lint (ruff, configured in pyproject.toml), as CI runs it.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The test suite CI runs (slow tests excluded; `make test-all` runs them too), one pytest-xdist worker per core
# (PYTEST_WORKERS=0: in one process), each worker's torch on one thread so the workers do not oversubscribe the cores.
PYTEST_WORKERS ?= auto
PYTEST := OMP_NUM_THREADS=1 $(BIN)/python -m pytest -n $(PYTEST_WORKERS)
test: $(STAMP)
	$(PYTEST) -m "not slow" $(ARGS)

test-all: $(STAMP)
	$(PYTEST) $(ARGS)

clean:
	rm -rf $(VENV) outputs multirun data/cache
