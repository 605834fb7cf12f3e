# selfcam: two commands from a fresh clone (Python 3.11 + pip):
#   make demo   install the runtime into .venv/ and image the demo roster on the simulated rig
#   make test   install the runtime and every tool (test, bench, lint) into .venv/, and the
#               Debian packages the firmware tests need, and PlantCV into .venv-plantcv/, then lint
#               and run every test
VENV := .venv
PY := $(VENV)/bin/python
PYTHON ?= python3
# PlantCV gets a venv of its own: its opencv-python would overwrite .venv's cv2 (docs/plantcv.md)
PLANTCV_VENV := .venv-plantcv
# the requirement is the `plantcv` extra in pyproject.toml, so that its pin is kept in one place
PLANTCV_REQUIREMENT = $(shell $(PYTHON) -c 'import tomllib; print(*tomllib.load(open("pyproject.toml", "rb"))["project"]["optional-dependencies"]["plantcv"])')

.PHONY: install install-runtime install-plantcv demo lint test test-fast

# Each marker file records one install; editing pyproject.toml redoes it.
$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(VENV)/.installed-runtime: pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-dev: pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $@ $(VENV)/.installed-runtime

install-runtime: $(VENV)/.installed-runtime

install: $(VENV)/.installed-dev

$(PLANTCV_VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(PLANTCV_VENV)
	$(PLANTCV_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(PLANTCV_VENV)/bin/python -m pip install --quiet "$(PLANTCV_REQUIREMENT)"
	touch $@

install-plantcv: $(PLANTCV_VENV)/.installed

demo: install-runtime
	$(VENV)/bin/selfcam night --site configs/site.example.toml --day 7

lint: install
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

test: lint install-plantcv
	scripts/install-system-deps.sh
	$(PY) -m pytest -q

test-fast: install
	$(PY) -m pytest -q -m "not slow"
