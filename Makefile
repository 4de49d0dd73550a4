# Two commands a fresh clone needs: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# the ground station the tests drive; without its own requirements (pyproject.toml's test extra)
MAVPROXY ?= MAVProxy>=1.8.70,<1.9

.PHONY: demo test stress bench venv clean

$(STAMP): pyproject.toml graphs/_plankernel.c
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or make PYTHON=/path/to/python3.11)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	$(PY) -m pip install -q --no-deps '$(MAVPROXY)'
	@# a venv made before MAVProxy came without its requirements holds opencv-python too; both
	@# wrote cv2/, so removing it takes shared files: headless is reinstalled over them
	@if $(PY) -m pip show -q opencv-python >/dev/null 2>&1; then \
	  $(PY) -m pip uninstall -q -y opencv-python && \
	  $(PY) -m pip install -q --force-reinstall --no-deps \
	    "opencv-python-headless==$$($(PY) -c 'import importlib.metadata as m; print(m.version("opencv-python-headless"))')"; \
	fi
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/robustloc demo --out out/demo

# the suite on JOBS pytest-xdist workers, each test file on one worker (its fixtures and order
# kept); most tests wait on real sockets, clocks and child processes, so three workers on two
# cores keep the cores busier than two, while one waits (docs/testing.md, "Three workers").
# The files go out in tests/conftest.py's order (the long few-test files first), not xdist's own.
# Bytecode is cached (__pycache__/, ignored by git) even where the environment says not to
# (PYTHONDONTWRITEBYTECODE=1): without it each worker rewrote and compiled every test module
# again (about 10 s of CPU a worker, 2.5 s from the cache) and each process a test spawns
# compiled the package again.
JOBS ?= 3
test: $(STAMP)
	PYTHONDONTWRITEBYTECODE= $(PY) -m pytest -q -x -n $(JOBS) --dist loadfile --no-loadscope-reorder --durations=15

# the fault tests under CPU load: HOGS busy processes beside them, RUNS times in a row
HOGS ?= 2
RUNS ?= 5
FAULT_TESTS := tests/test_faults_kill.py tests/test_faults_link.py tests/test_faults_reboot.py
stress: $(STAMP)
	@pids=""; for i in $$(seq $(HOGS)); do (while :; do :; done) & pids="$$pids $$!"; done; \
	trap 'kill $$pids 2>/dev/null' EXIT; \
	for r in $$(seq $(RUNS)); do echo "stress run $$r/$(RUNS), $(HOGS) CPU hogs"; \
	  PYTHONDONTWRITEBYTECODE= $(PY) -m pytest -q -x -p no:cacheprovider $(FAULT_TESTS) || exit 1; done

# every benchmark with its defaults; no_guard.py is a report over two compare folders (docs/policy.md)
BENCHMARKS := $(filter-out benchmarks/no_guard.py,$(sort $(wildcard benchmarks/*.py)))
bench: $(STAMP)
	for b in $(BENCHMARKS); do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache
