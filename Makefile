# The two commands a newcomer runs on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast fuzz lint docs bench clean ros2-msgs

# pytest-xdist workers. The live layer mostly waits on wall-clock runs (a loop of 10 ms periods, a
# service starting), so `make test` runs more workers than there are cores; the unit layer computes,
# so `make test-fast` runs one a core. TEST_WORKERS=0 runs the suite in one process.
CORES := $(shell nproc 2>/dev/null || echo 2)
TEST_WORKERS ?= $(shell echo $$(( $(CORES) * 2 > 4 ? $(CORES) * 2 : 4 )))
FAST_WORKERS ?= $(CORES)

# pip byte-compiles what it installs one file at a time (half the install's time on 2 cores);
# compileall does it on every core.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet --no-compile -e '.[test]'
	$(BIN)/python -m compileall -q -j 0 $(VENV)/lib
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/sdnloop demo $(ARGS)

# mypy beside a first collection of the suite: the collection writes the test modules' rewritten
# bytecode (pytest's assertion rewriting, 7 of the 12 CPU-s a collection costs), which every worker
# then loads instead of rewriting each module again; it is written even where the environment says
# PYTHONDONTWRITEBYTECODE.
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/mypy & mypy=$$!; \
	PYTHONDONTWRITEBYTECODE= $(BIN)/python -m pytest -q --collect-only $(PYTEST_ARGS) >/dev/null; \
	collected=$$?; wait $$mypy && [ $$collected -eq 0 ]
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup $(PYTEST_ARGS)

# The unit layer (tests/unit, less what is marked slow) in well under a minute; `make test` runs all,
# `$(BIN)/python -m pytest -m slow` only the live layer and the long fuzz runs.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n $(FAST_WORKERS) -m "not slow" tests/unit $(PYTEST_ARGS)

# The fuzz tests under their long profile (tests/fuzzing.py): 100 000 examples a test where `make test`
# draws 150, for a nightly run; no per-test time limit.
fuzz: $(STAMP)
	SDNLOOP_FUZZ=long $(BIN)/python -m pytest -q -n $(FAST_WORKERS) --timeout 0 -k fuzz \
		tests/unit/test_fuzz_inputs.py tests/unit/test_distributions.py $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/mypy

# The sdnloop_msgs ROS 2 package (ros2/sdnloop_msgs) from its one source, sdnloop/log/rosbag2.py;
# a test fails while the files in the repository differ from what this writes.
ros2-msgs: $(STAMP)
	$(BIN)/python -c 'from sdnloop.log.rosbag2 import write_package; write_package("ros2/sdnloop_msgs")'

# The tour notebook (docs/tour.py) executed on a Jupyter kernel and rendered with its outputs as
# docs/tour.md, its figures in docs/tour-figures/; a test fails while docs/tour.md is not the
# rendering of the current docs/tour.py.
docs: $(STAMP)
	$(BIN)/python docs/render_tour.py

bench: $(STAMP)
	$(BIN)/python -m bench.run_all

clean:
	rm -rf $(VENV) build *.egg-info
