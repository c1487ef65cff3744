# Two commands for a new user: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench clean

$(BIN)/python:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) (set PYTHON=...)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $(STAMP)

# The rehearsal steps the design's x load on the virtual Ragnar, at the file's period, from the
# nearest pose to home whose step stays inside the file's singularity margins (home's parallel
# measure, 0.057, is below the 0.1 the gains hold to; ragnar hil's start line names the pose), on a
# virtual bus that applies each torque 10 ms after its SYNC (the runner measures and compensates it).
demo: $(STAMP)
	$(BIN)/ragnar tune --out out/tune
	$(BIN)/ragnar hil --gains out/tune/gains.toml --virtual --duration 2 --wrench 0.5 0 0 0 --virtual-delay-ms 10

# The model tests mostly wait for XLA, which compiles on one thread: two worker processes, each
# taking whole files (a module's fixtures are built once). The HIL tests run after them, on two
# workers as well (their real-time runs assert only a safe end).
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --ignore-glob='tests/test_hil_*'
	$(BIN)/python -m pytest -q -n 2 tests/test_hil_*.py

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_dynamics.py
	$(BIN)/python benchmarks/bench_sweep.py
	$(BIN)/python benchmarks/bench_tune.py
	$(BIN)/python benchmarks/bench_hil.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
