# `make demo` and `make test` do all the set-up: a .venv with the CPU build of torch, then ddeval in editable mode.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.ddeval-installed
TORCH_SPEC ?= torch==2.13.0
DEMO_DIR ?= data/synthetic-mini
# two pytest workers share the 2 cores (tests/conftest.py: one torch thread each); TEST_WORKERS=0 runs in one process
TEST_WORKERS ?= 2

.PHONY: setup demo test lint clean

setup: $(STAMP)

$(STAMP): setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet --no-compile "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet --no-compile -e ".[dev,video]"
	@# byte-compile on every core (pip does it on one: half of the set-up time); the few files of other Python
	@# versions that do not compile (torch's py312 test helpers) are compiled by no one, as pip skips them too
	$(PY) -m compileall -q -j 0 $(VENV)/lib > /dev/null 2>&1 || true
	touch $(STAMP)

demo: setup
	$(VENV)/bin/ddeval demo --data $(DEMO_DIR)

test: setup
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=15

lint: setup
	$(VENV)/bin/ruff check ddeval plugins tests tools

clean:
	rm -rf $(VENV) build *.egg-info
