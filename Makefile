# selfcam: two commands from a fresh clone (Python 3.11 + pip):
#   make demo   install into .venv/ and image the demo roster on the simulated rig
#   make test   install into .venv/ (and the Debian packages the firmware tests need) and run every test
VENV := .venv
PY := $(VENV)/bin/python
PYTHON ?= python3

.PHONY: install demo test test-fast clean-demo

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $@

install: $(VENV)/.installed

demo: install
	$(VENV)/bin/selfcam night --site configs/site.example.toml --day 7

test: install
	scripts/install-system-deps.sh
	$(PY) -m pytest -q

test-fast: install
	$(PY) -m pytest -q -m "not slow"
