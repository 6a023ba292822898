# attitude-rig — `make demo`, `make check` and `make test` build .venv from nothing, then run.
# make check: the fast tier (lint, types, tests not marked slow; about 5 minutes on 2 cores).
# make test:  everything (what CI runs, .ci/run).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo check test lint typecheck pytest pytest-fast bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	$(BIN)/python -m compileall -q fusion imu vision services  # our modules' bytecode: an editable install writes none, and where PYTHONDONTWRITEBYTECODE is set every process would compile them again (~0.05 s a start)
	$(BIN)/python -m fusion.filter_kernels  # compile the numba kernels into their cache once (~40 s of CPU)
	$(BIN)/python -m fusion.live_kernels  # the live API's compiled estimate and steady-sample step likewise (~25 s of CPU)
	$(BIN)/python -c "from vision.estimators.surface.estimator import compile_kernels; compile_kernels()"  # the vision kernels likewise (~16 s of CPU)
	$(BIN)/python -c "from services.io.png_kernel import compile_kernel; compile_kernel()"  # the PNG reader's row filter likewise (~1 s)
	$(BIN)/python -m fusion.kernels_aot || echo "offline kernels not built ahead of time (a C compiler?): numba's JIT runs them"  # (~40 s of CPU; rig fuse then loads no numba)
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/rig demo

check: lint typecheck pytest-fast

test: lint typecheck pytest

lint: $(STAMP)
	$(BIN)/ruff check .

typecheck: $(STAMP)
	$(BIN)/mypy fusion imu vision services

pytest: $(STAMP)
	$(BIN)/pytest -q -n logical --dist loadfile  # one worker per CPU, each test file on one worker (its module fixtures are set up once)

pytest-fast: $(STAMP)
	$(BIN)/pytest -q -n logical --dist loadfile -m "not slow"

bench: $(STAMP)
	$(BIN)/python bench/render.py
	$(BIN)/python bench/paper.py
	$(BIN)/python bench/fusion.py
	$(BIN)/python bench/allan.py
	$(BIN)/python bench/latency.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
