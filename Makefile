# avapp: the first two targets are all a new machine needs.
#   make sim    run the simulator demo (creates .venv on first use)
#   make test   lint, type-check and run the test suite (creates .venv on first use)

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SCENARIO ?= cone-track

.PHONY: sim sim-fast test lint browser bench test-jetson-pins clean

$(BIN)/.installed: requirements.txt requirements-dev.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements.txt -r requirements-dev.txt
	# pyvesc 1.0.5 declares a dependency name that now resolves to an unrelated
	# package; its real import (PyCRC) comes from pythoncrc, in requirements.txt.
	$(BIN)/python -m pip install --quiet --no-deps pyvesc==1.0.5
	# The optional train extra (pyproject), for the training test.
	$(BIN)/python -m pip install --quiet torch==2.13.0 onnx==1.23.2
	# The optional ray extra, for the sweep test on a local Ray cluster (about 10 s to install).
	$(BIN)/python -m pip install --quiet ray==2.61.0
	touch $@

# In real time the cameras' pipeline (eight eyes rendered, four images detected
# at 10 Hz) needs about two cores beside the app: with fewer than four, the demo
# takes the fast path (truth perception) and says so. PERCEPTION=camera|truth
# chooses; `make sim-fast` always runs the cameras (lock-step: slower, exact).
CORES := $(shell nproc 2>/dev/null || echo 1)
PERCEPTION ?= $(if $(filter 0 1 2 3,$(CORES)),truth,camera)

sim: $(BIN)/.installed
	@echo "make sim: $(PERCEPTION) perception ($(CORES) cores; PERCEPTION=camera|truth to choose)"
	$(BIN)/python -m avapp --sim --scenario $(SCENARIO) --set 'sim.perception="$(PERCEPTION)"' --out runs/$(SCENARIO)

sim-fast: $(BIN)/.installed
	$(BIN)/python -m avapp --sim --fast --scenario $(SCENARIO) --out runs/$(SCENARIO)

lint: $(BIN)/.installed
	$(BIN)/ruff check
	$(BIN)/mypy

# Two workers, a file to each (module fixtures stay shared), then the tests that
# run against the wall clock alone, so that the other half's load cannot make them late.
test: lint browser
	$(BIN)/python -m pytest -n 2 --dist loadfile -m "not realtime"
	$(BIN)/python -m pytest -m realtime

# The live-view test drives Debian's Chromium (playwright's own browser download is not reachable).
# On CI, as root, install it where it is missing; never fail the build over it (the test then skips).
browser:
	@if [ -n "$$CI" ] && [ "$$(id -u)" = 0 ] && ! command -v chromium >/dev/null 2>&1; then \
		if command -v apt-get >/dev/null 2>&1 && apt-get update -qq >/dev/null 2>&1 && \
			DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null 2>&1; then \
			echo "chromium installed for the live-view test"; \
		else echo "chromium not installed: the live-view browser test will skip"; fi; \
	fi

bench: $(BIN)/.installed
	$(BIN)/python -m benchmarks.sim_realtime
	$(BIN)/python -m benchmarks.control_jitter

# The Jetson's older pins (numpy 1.26, OpenCV 4.11, ONNX Runtime 1.18) on Python 3.10.
# The first Python 3.10 that runs (a pyenv shim may exist without one behind it).
PYTHON310 ?= $(shell for p in python3.10 $(HOME)/.pyenv/versions/3.10*/bin/python3.10; do \
	$$p -c 'import sys' 2>/dev/null && { echo $$p; break; }; done)
JETSON_VENV := .venv-jetson
$(JETSON_VENV)/.installed: requirements-jetson.txt requirements-dev.txt
	$(PYTHON310) -m venv $(JETSON_VENV)
	$(JETSON_VENV)/bin/python -m pip install --quiet -r requirements-jetson.txt -r requirements-dev.txt
	$(JETSON_VENV)/bin/python -m pip install --quiet --no-deps pyvesc==1.0.5
	touch $@

test-jetson-pins: $(JETSON_VENV)/.installed
	$(JETSON_VENV)/bin/mypy --python-version 3.10
	$(JETSON_VENV)/bin/python -m pytest

clean:
	rm -rf $(VENV) $(JETSON_VENV) runs .pytest_cache .mypy_cache .ruff_cache
