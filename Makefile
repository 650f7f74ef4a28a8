# Each target builds .venv on a fresh machine first; torch==2.13.0 resolves to the CPU wheel on disk.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv test lint demo demo-quick clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[server,client,dev]'
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q tests

lint: $(STAMP)
	$(BIN)/ruff check .

demo: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(BIN)/condo demo

demo-quick: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(BIN)/condo demo --quick

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
