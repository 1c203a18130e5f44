# Two entry points for a fresh clone: `make run` and `make test`.
# Each creates .venv (Python >= 3.11) and installs the package on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# pytest-xdist workers for the in-process tests; then the real-time flights two at a time
# (each file on one worker: they share stacks; a real-time stack of 3 needs about a quarter
# of a core, and its tests hold wall-clock budgets: three at a time stalled a console ~1 s
# on a 2-vCPU guest), the lockstep flights judged from their files
# two at a time (a shared stack's tests on one worker: xdist_group), the other multi-process
# tests two at a time (each file on one worker), and the tests that time the wall clock alone
JOBS   ?= 2

.PHONY: run paper test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

# The main job on built-in defaults: the console on a simulated 3-vehicle formation
# (bridge + radio + 3 companion processes, real time); q quits and stops them all.
run: $(STAMP)
	$(BIN)/groundstation --sitl 3

# The paper's Section 4.1 scenario in the batch simulator, with Figs. 4-12 as PNGs.
paper: $(STAMP)
	$(BIN)/sim-bridge batch --scenario paper-cyclic --out runs/paper-cyclic
	$(BIN)/sim-bridge plot runs/paper-cyclic

# lint and types first (pyproject.toml: [tool.ruff], [tool.mypy]), beside the compile of the
# numba kernels into their disk cache (tests/warm_jit.py, its two halves side by side: the test
# workers then load them), then the suite
test: $(STAMP)
	$(BIN)/python tests/warm_jit.py batch & warm1=$$!; \
	$(BIN)/python tests/warm_jit.py rest & warm2=$$!; \
	$(BIN)/ruff check . && $(BIN)/mypy; lint=$$?; \
	wait $$warm1; jit1=$$?; wait $$warm2; jit2=$$?; \
	[ $$lint -eq 0 ] && [ $$jit1 -eq 0 ] && [ $$jit2 -eq 0 ]
	$(BIN)/python -m pytest -q -n $(JOBS) -m "not sitl and not timing"
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "realtime"
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -m "lockstep"
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "sitl and not timing and not realtime and not lockstep"
	$(BIN)/python -m pytest -q -m "timing and not realtime and not lockstep"

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_batch.py
	$(BIN)/python benchmarks/bench_metrics.py --sweep 8
	$(BIN)/python benchmarks/bench_sitl.py
	$(BIN)/python benchmarks/bench_groundstation.py

clean:
	rm -rf $(VENV) runs
