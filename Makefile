# Setup, tests and the main job. `make setup` needs only python3 (>= 3.10) and pip.
VENV ?= .venv
PYTHON := $(VENV)/bin/python

.PHONY: setup test test-slow lint

setup:
	python3 -m venv $(VENV)
	$(PYTHON) -m pip install --upgrade pip
	$(PYTHON) -m pip install torch==2.13.0
	$(PYTHON) -m pip install -e '.[dev]'

test:  # one worker process per core (pytest-xdist), each on one torch thread (tests/conftest.py)
	$(PYTHON) -m pytest -q -n auto

test-slow:  # the same way
	$(PYTHON) -m pytest -q -m slow -n auto

lint:  # ruff and mypy on everything: pipeline, modules, recipes and tests (pyproject.toml)
	$(PYTHON) -m ruff check pipeline modules recipes tests
	$(PYTHON) -m mypy
