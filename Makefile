# Two commands do all set-up: `make run` and `make test`. Both create .venv when it is missing.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
# Wall-clock budget of the CMA-ES stage of `make run` (Algorithm 1 step 4).
EVOLVE_SECONDS ?= 900

.PHONY: run test lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# torch first, pinned: pip then takes the local CPU wheel instead of a multi-GB CUDA build.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[test,baselines]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/dualm pipeline --preset fast --evolve-seconds $(EVOLVE_SECONDS)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy common worker coordinator pretrain experiments
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/env_throughput.py

clean:
	rm -rf $(VENV) build *.egg-info
