# Two commands do everything on a fresh machine: `make demo` (main job) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-slow test-rclpy clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned: the local CPU build (an unpinned torch pulls a multi-GB CUDA build)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m sim_bridge.demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

# The rclpy backend's tests against real ROS 2 Jazzy rclpy (PyPI wheels) in a throwaway venv,
# never in .venv (where the backend selection would then pick rclpy).
ROS_WHEELS := 'ros-jazzy-rclpy[fastrtps]' ros-jazzy-std-msgs ros-jazzy-sensor-msgs ros-jazzy-trajectory-msgs \
	ros-jazzy-diagnostic-msgs ros-jazzy-geometry-msgs ros-jazzy-rosgraph-msgs
.rosvenv/.installed:
	$(PY) -m venv .rosvenv
	.rosvenv/bin/pip install -q $(ROS_WHEELS)
	touch .rosvenv/.installed

test-rclpy: $(STAMP) .rosvenv/.installed
	LASER_ROS_RCLPY_PYTHON=.rosvenv/bin/python $(BIN)/python -m pytest -q tests/comm

clean:
	rm -rf $(VENV) .rosvenv runs data .pytest_cache
