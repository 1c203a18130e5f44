# Two entry points for a fresh clone: `make run` and `make test`.
# Each creates .venv (Python >= 3.11) and installs the package on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

# The main job on built-in defaults.
run: $(STAMP)
	$(BIN)/sim-bridge batch --scenario paper-cyclic --out runs/paper-cyclic
	$(BIN)/sim-bridge plot runs/paper-cyclic

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) runs
