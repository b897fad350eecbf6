# Every target creates .venv when it is missing: torch 2.13.0 (CPU) first, then the project with all
# its extras ([all]) and the development tools.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The floor check (test-floor). $(FLOOR): the core and the test tools at their lowest declared
# versions, no extras, so the planner's tests show the core working alone. $(FLOOR_X): every extra at
# its lowest version (the [dev] tools too), layered over $(FLOOR) by a .pth file (torch is not
# installed twice), with the core's floors as constraints and checked after the install.
FLOOR         := .venv-floor
FLOOR_X       := $(FLOOR)/extras
FLOOR_STAMP   := $(FLOOR)/.installed
FLOOR_X_STAMP := $(FLOOR_X)/.installed
FLOOR_ENV     := NUMBA_CACHE_DIR=$(CURDIR)/$(FLOOR)/numba-cache
# one process: two xdist workers would each compile numba's kernels into the fresh cache (measured:
# twice the CPU time and a longer run on 2 cores)
FLOOR_PYTEST  := -m pytest -q -p no:cacheprovider
FLOOR_TESTS   := tests/test_planner.py tests/kinematics tests/losses tests/model tests/scene/test_features.py \
                 tests/refine tests/perception tests/test_imports.py
FLOOR_X_TESTS := tests/refine/test_reference.py tests/refine/test_osqp_guards.py tests/scene/test_av2.py \
                 tests/scene/test_reader_bad_input.py tests/eval/report tests/scene/test_highway.py \
                 tests/perception/test_detector.py tests/perception/test_pipeline.py \
                 tests/test_imports.py::test_the_simulator_adapter_changes_neither_the_environment_nor_highway_envs_classes
# (slow: a local Ray cluster of 2 CPUs gives the serial run's rows)
FLOOR_RAY     := tests/eval/test_ray.py::test_ray_gives_the_serial_runs_rows_and_files

.PHONY: demo test test-all test-floor test-wheel bench lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[all,dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/boxplan demo

test: $(STAMP)
	$(PY) -m pytest -q -n 2

# The slow checks, the wheel check among them (tests/test_wheel.py), then the floor check.
test-all: $(STAMP)
	$(PY) -m pytest -q -n 2 -m ''
	$(MAKE) test-floor

# The wheel alone: `pip wheel .`, installed into a scratch venv, run from outside the source tree.
test-wheel: $(STAMP)
	$(PY) -m pytest -q -m slow tests/test_wheel.py

$(FLOOR_STAMP): pyproject.toml .ci/floors.py
	rm -rf $(FLOOR)
	python3 -m venv $(FLOOR)
	python3 .ci/floors.py core test > $(FLOOR)/floors.txt
	$(FLOOR)/bin/pip install -q -r $(FLOOR)/floors.txt
	$(FLOOR)/bin/python .ci/floors.py --check core test
	touch $(FLOOR_STAMP)

$(FLOOR_X_STAMP): $(FLOOR_STAMP)
	rm -rf $(FLOOR_X)
	python3 -m venv $(FLOOR_X)
	$(FLOOR)/bin/python -c "import sysconfig; print(sysconfig.get_path('purelib'))" > \
	    $$($(FLOOR_X)/bin/python -c "import sysconfig; print(sysconfig.get_path('purelib'))")/floor.pth
	python3 .ci/floors.py dev > $(FLOOR_X)/floors.txt
	$(FLOOR_X)/bin/pip install -q -c $(FLOOR)/floors.txt -r $(FLOOR_X)/floors.txt
	$(FLOOR_X)/bin/python .ci/floors.py --check core dev
	touch $(FLOOR_X_STAMP)

# pyproject's floors from the source tree: the core alone on the planner's tests, then the extras on
# the tests of their parts (simulator, Argoverse 2 reader, cvxpy reference, reports, Ray, detector).
test-floor: $(FLOOR_STAMP) $(FLOOR_X_STAMP)
	$(FLOOR_ENV) $(FLOOR)/bin/python $(FLOOR_PYTEST) $(FLOOR_TESTS)
	$(FLOOR_ENV) $(FLOOR_X)/bin/python $(FLOOR_PYTEST) $(FLOOR_X_TESTS)
	$(FLOOR_ENV) $(FLOOR_X)/bin/python $(FLOOR_PYTEST) -m slow $(FLOOR_RAY)

bench: $(STAMP)
	for b in bench/[!_]*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

lint: $(STAMP)
	$(VENV)/bin/ruff check boxplan tests bench

clean:
	rm -rf $(VENV) $(FLOOR) .pytest_cache build *.egg-info
