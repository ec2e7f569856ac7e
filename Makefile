# The two quick-start commands: `make demo` (main job on the synthetic world) and `make test`.
# Each creates .venv with the CPU torch wheel and builds the native ops on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.uno-installed
# pytest-xdist workers; tests/conftest.py gives each its share of the cores' threads. --dist worksteal: a
# worker that runs dry takes queued tests from the other (test lengths run from 0.01 s to 30 s).
TEST_WORKERS ?= 2

$(STAMP): pyproject.toml CMakeLists.txt $(wildcard csrc/*) $(wildcard uno_ext/*.py)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "torch==2.13.0" pybind11 scikit-build-core cmake ninja pytest pytest-xdist
	$(PY) -m pip install -q --no-build-isolation -e ".[test]"
	touch $(STAMP)

.PHONY: install test test-slow demo bench
install: $(STAMP)

# `make test` leaves out the tests marked slow (long end-to-end and compile runs) and says how many;
# `make test-slow` runs those; CI (.ci/run) runs both.
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist worksteal -m "not slow" tests

test-slow: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist worksteal -m slow tests

demo: $(STAMP)
	$(VENV)/bin/uno demo --out runs/demo

bench: $(STAMP)
	for f in bench/bench_*.py; do $(PY) $$f; done
