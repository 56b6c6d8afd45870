# code-torchrl: the everyday commands.
#
#   make train   train CoDe on 2U1O with the small default budget (extra Hydra overrides: ARGS="seed=1 env=3u2o")
#   make test    run the test suite on 2 workers (extra pytest flags: PYTEST_ARGS="-m 'not slow' -x";
#                PYTEST_WORKERS=0 for one process)
#   make bench   run the benchmarks in bench/ (extra flags: ARGS=...)
#   make lint    check the code with ruff (the rules in pyproject.toml)
#   make venv    create/update .venv (done automatically by the targets above)
#   make clean   remove build and test artefacts; `make distclean` also removes .venv
#
# Every target works on a fresh clone: the virtual environment is created on first use
# and reinstalled only when pyproject.toml or constraints.txt change.

SHELL := /bin/bash

VENV    ?= .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
EXTRAS  ?= dev,bench,vmas,launchers,deploy,orca,stats
# Interpreter used to create the venv: python3.11 if present, else python3.
PYTHON  ?= $(shell command -v python3.11 2>/dev/null || command -v python3)

ARGS        ?=
PYTEST_ARGS ?=
# pytest-xdist workers (one per core of the 2-core machines it is sized for; 0 runs in this process);
# --dist loadfile keeps each file's module fixtures in one worker
PYTEST_WORKERS ?= 2
BENCH       ?= bench/env_throughput.py

.PHONY: venv train test bench lint clean distclean

venv: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@test -x "$(PY)" || { echo "creating $(VENV) with $(PYTHON)"; "$(PYTHON)" -m venv "$(VENV)"; }
	"$(PY)" -m pip install --upgrade pip
	"$(PY)" -m pip install -c constraints.txt -e ".[$(EXTRAS)]"
	@touch "$(STAMP)"

train: venv
	"$(PY)" -m code_torchrl.train $(ARGS)

test: venv
	"$(PY)" -m pytest -n $(PYTEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

bench: venv
	@test -f "$(BENCH)" || { echo "no benchmark script at $(BENCH)"; exit 1; }
	"$(PY)" "$(BENCH)" $(ARGS)

lint: venv
	"$(PY)" -m ruff check code_torchrl envs losses conf tests bench examples

clean:
	rm -rf build dist *.egg-info .pytest_cache .hypothesis
	find . -path "./$(VENV)" -prune -o -type d -name __pycache__ -print0 | xargs -0 -r rm -rf

distclean: clean
	rm -rf "$(VENV)"
