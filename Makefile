# Two commands do all the set-up on a fresh machine:
#   make demo   create .venv, install the station, run the main job on the simulated benches
#   make test   the same venv plus test extras, lint, the whole test suite
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= demo-output

.PHONY: demo test lint format bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,pylon]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/station demo --out $(OUT)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest -q

format: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	$(BIN)/python bench/centroid_speed.py
	$(BIN)/python bench/calibration_peer.py
	$(BIN)/python bench/sim_render_speed.py
	$(BIN)/python bench/scurve_procedure.py
	$(BIN)/python bench/distortion_chain.py --seeds 4
	$(BIN)/python bench/export_memory.py
	$(BIN)/python bench/study_coverage.py --trials 400 --speedup 16

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
