# Fresh machine: `make demo` or `make test` creates .venv and installs the pinned dependencies first.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo demo-truth test lint bench addon clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -e '.[dev,blender]'
	touch $(STAMP)

# The main job on the shipped demo site with the shipped network, then the comparison with its truth.
demo: $(STAMP)
	$(BIN)/debris-twin run scenes/demo/images -o out/demo
	$(BIN)/debris-twin evaluate out/demo scenes/demo

# The same with the site's true masks in the network's place: what the geometry alone achieves.
demo-truth: $(STAMP)
	$(BIN)/debris-twin run scenes/demo/images -o out/demo_truth --truth-labels scenes/demo/truth/labels
	$(BIN)/debris-twin evaluate out/demo_truth scenes/demo

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python scripts/bench_measure_risk.py

# The Blender extension zip, built and validated with the CLI that ships inside the bpy wheel.
BLENDER_EXT := $(VENV)/lib/python3.11/site-packages/bpy/5.0/scripts/addons_core/bl_pkg/cli/blender_ext.py
addon: $(STAMP)
	mkdir -p build
	$(BIN)/python $(BLENDER_EXT) build --source-dir . --output-dir build
	$(BIN)/python $(BLENDER_EXT) validate build/debris_twin-0.1.0.zip

clean:
	rm -rf $(VENV) out build *.egg-info
