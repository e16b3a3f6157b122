# `make test` sets itself up on a fresh machine: it creates .venv if missing, installs the pinned
# requirements (again whenever requirements.txt changes) and runs the test suite.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: test bench preview clean

$(VENV)/.installed: requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	touch $@

test: $(VENV)/.installed
	$(PY) -m pytest -q

bench: $(VENV)/.installed
	$(PY) benchmarks/bench_world.py

preview: $(VENV)/.installed
	$(PY) -m common.world --preview preview.png --scene lab --layout-seed 3

clean:
	rm -rf $(VENV) .pytest_cache
