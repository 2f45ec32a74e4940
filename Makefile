# Two entry points for a fresh machine (only Python >= 3.11 needed):
#   make run   -- install into .venv and run the main job on the embedded default
#   make test  -- install into .venv (with test extras) and run the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

.installed-run: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e .
	touch $@

.installed-test: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e ".[test,dev]"
	touch $@

run: .installed-run
	$(BIN)/ewrehab fusion --out report

test: .installed-test
	$(BIN)/python -m pytest -n 2

bench: .installed-test
	$(BIN)/python bench/sensing.py

.PHONY: run test bench
