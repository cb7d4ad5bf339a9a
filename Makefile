# Fresh machine: `make demo` or `make test` creates .venv and installs the pinned dependencies first.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -e '.[dev,blender]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/debris-twin measure scenes/demo_labelled.ply -o out/demo
	$(BIN)/debris-twin risk out/demo

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python scripts/bench_measure_risk.py

clean:
	rm -rf $(VENV) out build *.egg-info
