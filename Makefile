# fjm: two commands a newcomer needs, `make demo` and `make test`; both rely on `make setup`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
PKGS   := fjm_description fjm_sim fjm_controller fjm_bridge
STAMP  := $(VENV)/.fjm-setup

# DDS stays on loopback for everything started from here. fjm-run and the tests claim a free
# ROS_DOMAIN_ID of their own unless one is set; the benchmarks use fixed private ones.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: setup demo test test-fast test-target bench firmware clean

setup: $(STAMP)

$(STAMP): requirements.txt $(foreach p,$(PKGS),$(p)/setup.py)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --disable-pip-version-check -q --upgrade pip
	$(BIN)/python -m pip install --disable-pip-version-check -q -r requirements.txt
	$(BIN)/python -m pip install --disable-pip-version-check -q --no-deps --config-settings editable_mode=compat $(foreach p,$(PKGS),-e ./$(p))
	touch $@

# The main job: sim, controller, setpoint and recorder as separate processes, then the report.
demo: setup
	$(BIN)/fjm-run --scenario paper-step --out out/demo

# Package linter tests first (one pytest per package: they share file names, as in ros2/examples),
# then the suite.
test: setup firmware
	for p in $(PKGS); do $(BIN)/python -m pytest -q -p no:cacheprovider $$p/test || exit 1; done
	$(BIN)/python -m pytest -q tests --ignore=tests/test_firmware_target.py

firmware:
	$(MAKE) -C fjm_bridge/firmware

# The STM32F411 image and the same firmware on QEMU's Cortex-M4 (needs gcc-arm-none-eabi,
# libnewlib-arm-none-eabi, qemu-system-arm; `make test` does not).
test-target: setup
	$(BIN)/python -m pip install --disable-pip-version-check -q -r requirements-target.txt
	$(MAKE) -C fjm_bridge/firmware target
	$(BIN)/python -m pytest -q -p no:cacheprovider tests/test_firmware_target.py

bench: setup
	$(BIN)/python scripts/bench_core.py
	$(BIN)/python scripts/bench_stack.py
	$(BIN)/python scripts/bench_bridge.py

clean:
	rm -rf $(VENV) build install log out
	$(MAKE) -C fjm_bridge/firmware clean
