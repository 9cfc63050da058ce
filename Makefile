# Self-documenting: `make help`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
CONSTRAINTS := constraints.txt
RUNTIME := $(VENV)/.installed-runtime
DEV := $(VENV)/.installed-dev

.PHONY: help demo test lint bench wheel clean

help: ## list targets
	@grep -E '^[a-z-]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*##/\t/'

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip >/dev/null

# the runtime only (what a station needs), at the pinned versions
$(RUNTIME): pyproject.toml $(CONSTRAINTS) | $(BIN)/python
	$(BIN)/pip install -c $(CONSTRAINTS) -e .
	touch $(RUNTIME)

# the runtime and the development extra (tests, linters, browser tests)
$(DEV): pyproject.toml $(CONSTRAINTS) | $(BIN)/python
	$(BIN)/pip install -c $(CONSTRAINTS) -e '.[dev]'
	touch $(RUNTIME) $(DEV)

demo: $(RUNTIME) ## set up (runtime only) and run the demo
	$(BIN)/rehab demo

test: $(DEV) ## set up (with the dev extra) and run the whole suite
	$(BIN)/python -m backend.warmup
	$(BIN)/pytest

lint: $(DEV) ## ruff + mypy
	$(BIN)/ruff check . && $(BIN)/ruff format --check . && $(BIN)/mypy

bench: $(RUNTIME) ## speed benchmarks (prints figures)
	$(BIN)/rehab bench

wheel: $(RUNTIME) ## build the wheel into dist/ (dashboard, migrations and presets included)
	$(BIN)/pip wheel --no-deps -w dist .

clean: ## remove the virtual environment and caches
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build dist
	find . -name __pycache__ -not -path "./.venv/*" -prune -exec rm -rf {} +
