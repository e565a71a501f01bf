# Each target creates the virtual environment .venv/ from requirements/lock.txt when absent.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup train test test-all lint bench clean

$(STAMP): requirements/lock.txt setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c requirements/lock.txt -e ".[test,sweep,gif,orca,pyflyt]"
	touch $(STAMP)

setup: $(STAMP)

## The default training run: MADDPG on cooperative navigation, N=3.
train: $(STAMP)
	$(PY) -m torchrl_safe_marl.train $(ARGS)

## The default test suite (what CI runs).
test: $(STAMP)
	$(PY) -m pytest -q -n 2 -m "not slow" $(ARGS)

## Everything, including the long learning tests.
test-all: $(STAMP)
	$(PY) -m pytest -q -n 2 $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: $(STAMP)
	$(PY) -m benchmarks.env_throughput

clean:
	rm -rf $(VENV) outputs multirun
