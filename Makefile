# Two commands do all the set-up on a fresh machine with only python3:
#   make demo   - the main job
#   make test   - the test suite
# Both create .venv and install the project on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
OUT    := out
BUS    ?= mavlink

.PHONY: demo test test-e2e bench fuzz scenarios wheel clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m sim.demo --out $(OUT) --bus $(BUS)

scenarios: $(STAMP)
	$(VENV)/bin/depth-sim scenario --all --out $(OUT)

# The tests that judge the machine's timing run first and alone, on a quiet machine; then the
# rest on several workers.
TEST_WORKERS ?= 3
test: $(STAMP)
	$(PY) -m pytest -q -m 'timing and not e2e'
	$(PY) -m pytest -q -n $(TEST_WORKERS) -m 'not timing and not e2e'

# Commission, identify and design end to end through the daemon and the simulated vehicle on its own
# clock at 2x (alone on a quiet machine: its command timing is the machine's);
# make test flies the same chain in lockstep.
test-e2e: $(STAMP)
	$(PY) -m pytest -q -m e2e

bench: $(STAMP)
	$(PY) -m bench.run --out $(OUT)/bench

# Coverage-guided fuzzing with atheris (an optional extra): FUZZ_RUNS inputs per harness.
FUZZ_RUNS ?= 200000
fuzz: $(STAMP)
	$(PY) -m pip install --quiet -e '.[fuzz]'
	$(PY) -m fuzz.run --runs $(FUZZ_RUNS)

# The wheel for the companion computer (docs/deploy.md), built with the venv's setuptools.
wheel: $(STAMP)
	$(PY) -m pip wheel --quiet --no-deps --no-build-isolation --wheel-dir $(OUT)/dist .

clean:
	rm -rf $(OUT) .pytest_cache
