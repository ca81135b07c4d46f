# `make run` and `make test` each set themselves up on a fresh machine:
# create .venv if missing, install the project with its dev, cluster and viz extras
# (the tests start a local Ray instance and read Rerun recordings back), then act.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[dev,cluster,viz]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/mono-slam run --out runs

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_datasets.py
	$(BIN)/python benchmarks/bench_scale.py
	$(BIN)/python benchmarks/bench_eval.py
	$(BIN)/python benchmarks/bench_frontend.py

clean:
	rm -rf $(VENV) runs .pytest_cache build *.egg-info
