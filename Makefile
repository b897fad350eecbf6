# Every target creates .venv when it is missing: torch 2.13.0 (CPU) first, then the project with all
# its extras ([all]) and the development tools.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The floor check's own venv: the core dependencies at their lowest declared versions, no extras.
FLOOR       := .venv-floor
FLOOR_STAMP := $(FLOOR)/.installed
# (tests/refine joins once its cvxpy reference checks skip without the [reference] extra)
FLOOR_TESTS := tests/test_planner.py tests/kinematics tests/losses tests/model tests/perception \
               tests/scene/test_features.py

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

# The slow checks (the wheel check among them: tests/test_wheel.py). The floor check (test-floor)
# joins them once the refiner's reference solvers load lazily (the core venv has no qpsolvers).
test-all: $(STAMP)
	$(PY) -m pytest -q -n 2 -m ''

# The wheel alone: `pip wheel .`, installed into a scratch venv, run from outside the source tree.
test-wheel: $(STAMP)
	$(PY) -m pytest -q -m slow tests/test_wheel.py

$(FLOOR_STAMP): pyproject.toml .ci/floors.py
	rm -rf $(FLOOR)
	python3 -m venv $(FLOOR)
	$(PY) .ci/floors.py > $(FLOOR)/floors.txt
	$(FLOOR)/bin/pip install -q -r $(FLOOR)/floors.txt 'pytest>=8' 'hypothesis>=6.100' 'pytest-xdist>=3.5'
	touch $(FLOOR_STAMP)

# The core's lowest versions (pyproject's floors) on the planner's tests, from the source tree; the
# extras are not installed there, so tests of their parts skip and the core is shown to work alone.
test-floor: $(STAMP) $(FLOOR_STAMP)
	$(FLOOR)/bin/pip list 2>/dev/null | grep -iE '^(torch|numpy|scipy|numba|osqp|piqp|shapely|opencv-python-headless|tqdm) '
	NUMBA_CACHE_DIR=$(CURDIR)/$(FLOOR)/numba-cache $(FLOOR)/bin/python -m pytest -q -n 2 -p no:cacheprovider $(FLOOR_TESTS)

bench: $(STAMP)
	for b in bench/[!_]*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

lint: $(STAMP)
	$(VENV)/bin/ruff check boxplan tests bench

clean:
	rm -rf $(VENV) $(FLOOR) .pytest_cache build *.egg-info
