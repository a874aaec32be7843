# Tank MPC stack - developer / CI entry points.
#   make setup   create $(VENV), install pinned deps + the 4 packages (editable), compile the solvers
#   make test    run the pytest suite: real-time tests, the others beside them under SCHED_IDLE
#   make run     run the paper scenario (writes results/); extra args: make run ARGS="..."
#   make colcon  colcon build of the 4 ament_python packages into build/ and install/
#   make bench   run the benchmark (bench/)
#   make soak    24 h of plant time in lockstep (~10 min): memory, constraints, solver (SOAK_HOURS=24)
#   make clean   remove build/ install/ log/ results/

VENV ?= .venv
PY = $(VENV)/bin/python
PIP = $(PY) -m pip
ARGS ?=
PYTEST_ARGS ?=

PACKAGES = tank_plant tank_estimator tank_mpc tank_bringup_scripts
SETUP_PYS = $(addsuffix /setup.py,$(PACKAGES))
STAMP = $(VENV)/.installed

.PHONY: setup run test colcon bench soak clean

$(STAMP): requirements.txt constraints.txt $(SETUP_PYS)
	@if [ ! -x "$(PY)" ]; then \
		if command -v python3.11 >/dev/null 2>&1; then python3.11 -m venv "$(VENV)"; \
		else python3 -m venv "$(VENV)"; fi; \
	fi
	$(PIP) install --upgrade pip
	$(PIP) install -r requirements.txt -c constraints.txt
	$(PIP) install --no-deps --no-build-isolation --config-settings editable_mode=compat $(addprefix -e ./,$(PACKAGES))
	touch $@

# The packages' byte code, written once: with PYTHONDONTWRITEBYTECODE set (as in CI), every node
# process would otherwise compile them again at each start. The controllers' compiled solvers,
# built into the per-user cache (about 3 s once, 1 s to find them there), so that the first run
# solves with them.
setup: $(STAMP)
	@$(PY) -m compileall -q $(foreach p,$(PACKAGES),$(p)/$(p)) tests
	@$(PY) -m tank_mpc.build_solvers

run: setup
	$(PY) -m tank_bringup_scripts.main_job $(ARGS)

# Two pytest sessions at once (tests/support/suite.py): the `realtime` tests at normal priority,
# the others beside them under SCHED_IDLE. No test collected at all is a failure.
test: setup
	$(PY) tests/support/suite.py $(PYTEST_ARGS)

colcon: setup
	$(PY) -m colcon build --base-paths $(PACKAGES) --build-base build --install-base install

bench: setup
	$(PIP) install -r requirements-bench.txt -c constraints.txt
	$(PY) -m bench.run $(ARGS)
	$(PY) -m bench.campaign_bench

SOAK_HOURS ?= 24
soak: setup
	TANK_SOAK_HOURS=$(SOAK_HOURS) $(PY) -m pytest -q -s -m slow tests/test_reliability_soak.py $(PYTEST_ARGS)

clean:
	rm -rf build/ install/ log/ results/
