# Two commands do everything on a fresh machine: `make demo` (main job) and `make test`.
# make test: the fast loop (everything not marked slow); make test-all: every test; .ci/run: CI.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-all test-slow test-figures test-dds lint clean

# torch first, pinned: the local CPU build (an unpinned torch pulls a multi-GB CUDA build); then
# the project with real ROS 2 Jazzy rclpy and the message packages from the package index
# (extra `ros`): every node runs on rclpy by default.
# constraints.txt pins the libraries a regenerated dataset depends on (same bytes next month).
$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -c constraints.txt -e '.[test,ros]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m sim_bridge.tools.demo

# The slowest tests are named at the end of each run, to keep the fast loop fast (docs/testing.md).
test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=10

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ''

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m 'slow and not figure'

# A figure of the paper reproduced end to end and its story asserted (tens of minutes on 2 cores):
# evidence for docs/results.md, run by hand after changing what the figure trains; not in CI.
test-figures: $(STAMP)
	$(BIN)/python -m pytest -q -m figure

# The fallback Cyclone DDS backend (hosts without the rclpy wheels): the node and pipeline tests
# again with every node forced onto it.
test-dds: $(STAMP)
	LASER_ROS_BACKEND=dds LASER_ROS_BACKEND_UNDER_TEST=dds $(BIN)/python -m pytest -q tests/test_nodes.py tests/test_pipeline.py tests/comm

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) .rosvenv runs data .pytest_cache
