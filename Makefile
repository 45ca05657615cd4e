# Two commands do all the set-up on a fresh machine:
#   make demo   create .venv, install the station from the lock, run the main job on the simulated
#               benches
#   make test   the same venv (its locked test extras included), lint, the whole test suite.
#               CI (.ci/run) first runs `make browser-deps` (Debian's chromium, chromium-driver
#               and poppler-utils for the report's browser tests, installed with apt-get when
#               missing; needs root), then `make test`, `make test-nosimd` and `make test-wheel`.
# Other targets:
#   make test-wheel    the station's wheel in a fresh venv (the locked runtime, hashes checked), run
#                      from a temporary folder outside the checkout: `station demo --quick`
#                      (.ci/test-wheel; the third CI pass)
#   make test-nosimd   the numerics-heavy tests again with numpy's SIMD dispatch switched off down
#                      to the baseline (another CPU's rounding; docs/architecture.md says why)
#   make test-latest   the suite in .venv-latest on the newest releases of every dependency
#                      (not the lock), to see an upstream change before it is locked
#   make lock          rewrite the lock files from pyproject.toml, keeping the locked versions
#                      that still fit (a new or removed dependency changes only what it needs)
#   make lock-upgrade  the same, every package at its newest release
#   make bench         the benchmarks (the bench extra from its own lock)
# The lock files pin every package with its hashes for CPython 3.11 on Linux x86-64:
#   requirements.lock        the dependencies, the test and pylon extras, the build backend
#   requirements-bench.lock  the same versions plus the bench extra
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
BENCH_STAMP := $(VENV)/.installed-bench
OUT ?= demo-output
LOCK := requirements.lock
BENCH_LOCK := requirements-bench.lock
LOCK_VENV := .venv-lock
LOCK_TOOL := uv==0.13.15
LOCK_TARGET := --python-version 3.11 --python-platform x86_64-manylinux_2_31
LOCK_FLAGS := $(LOCK_TARGET) --generate-hashes --custom-compile-command "make lock" --quiet
LATEST_VENV := .venv-latest
NUMERICS_TESTS := tests/analysis tests/procedures tests/sim
BROWSER_PACKAGES := chromium chromium-driver poppler-utils
# numpy's own list of SIMD dispatch targets: numpy switches off only the names it is given
NUMPY_DISPATCH = $$($(BIN)/python -c \
	"from numpy._core._multiarray_umath import __cpu_dispatch__; print(' '.join(__cpu_dispatch__))")

.PHONY: demo demo-quick test test-wheel test-nosimd test-latest browser-deps lock lock-upgrade lint format bench clean

# Everything from the lock, hashes checked; the station itself is built without isolation by the
# locked setuptools, so nothing unhashed is downloaded.
$(STAMP): pyproject.toml $(LOCK)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --require-hashes -r $(LOCK)
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/station demo --out $(OUT)

demo-quick: $(STAMP)
	$(BIN)/station demo --quick --out $(OUT)-quick

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest -q

# The third CI pass: the wheel, built by the locked setuptools of $(VENV), installed as a lab does.
test-wheel: $(STAMP)
	BUILD_PYTHON=$(BIN)/python PYTHON=$(PYTHON) .ci/test-wheel

# The second CI pass. STATION_EXPECT_NO_SIMD=1 makes tests/conftest.py refuse to start unless
# every dispatch target is off. OpenBLAS keeps its own kernels (OPENBLAS_CORETYPE untouched).
test-nosimd: $(STAMP)
	NPY_DISABLE_CPU_FEATURES="$(NUMPY_DISPATCH)" STATION_EXPECT_NO_SIMD=1 \
		$(BIN)/python -m pytest -q $(NUMERICS_TESTS)

test-latest:
	$(PYTHON) -m venv $(LATEST_VENV)
	$(LATEST_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(LATEST_VENV)/bin/python -m pip install --quiet --upgrade --upgrade-strategy eager \
		-e '.[test,pylon]'
	$(LATEST_VENV)/bin/python -m pip list --format=freeze > $(LATEST_VENV)/versions.txt
	@echo "newest releases: $(LATEST_VENV)/versions.txt"
	$(LATEST_VENV)/bin/python -m pytest -q

browser-deps:
	@missing=""; for p in $(BROWSER_PACKAGES); do \
		dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" \
			|| missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
		echo "apt-get install:$$missing"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing \
			> /dev/null; \
	fi

# uv resolves (the build backend of pyproject.toml included); it lives in its own venv.
lock: LOCK_MODE :=
lock-upgrade: LOCK_MODE := --upgrade
lock lock-upgrade:
	$(PYTHON) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/python -m pip install --quiet $(LOCK_TOOL)
	$(PYTHON) -c "import tomllib; \
		print(*tomllib.load(open('pyproject.toml', 'rb'))['build-system']['requires'], sep='\n')" \
		| $(LOCK_VENV)/bin/uv pip compile pyproject.toml - --extra test --extra pylon \
		$(LOCK_FLAGS) $(LOCK_MODE) -o $(LOCK)
	$(LOCK_VENV)/bin/uv pip compile pyproject.toml --extra test --extra pylon --extra bench \
		-c $(LOCK) $(LOCK_FLAGS) $(LOCK_MODE) -o $(BENCH_LOCK)

format: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

$(BENCH_STAMP): $(STAMP) $(BENCH_LOCK)
	$(BIN)/python -m pip install --quiet --require-hashes -r $(BENCH_LOCK)
	touch $(BENCH_STAMP)

bench: $(BENCH_STAMP)
	$(BIN)/python bench/centroid_speed.py
	$(BIN)/python bench/calibration_peer.py
	$(BIN)/python bench/sim_render_speed.py
	$(BIN)/python bench/scurve_procedure.py
	$(BIN)/python bench/distortion_chain.py --seeds 4
	$(BIN)/python bench/export_memory.py
	$(BIN)/python bench/study_coverage.py --trials 400 --speedup 16

clean:
	rm -rf $(VENV) $(LATEST_VENV) $(LOCK_VENV) $(OUT) $(OUT)-quick .pytest_cache
