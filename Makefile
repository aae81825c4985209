# The two quick-start commands: `make demo` and `make test`.
# Each creates .venv if it is missing, installs torch==2.13.0 first (a CPU wheel on this
# machine; an unpinned torch would pull a multi-GB CUDA build), then the package.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.sarpdsl-installed
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: demo test lint setup clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[all,dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/sarp demo prosthesis --out runs/demo

lint: $(STAMP)
	$(BIN)/ruff check sarpdsl tests benchmarks
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) build dist runs
