# `make demo` and `make test` do all the set-up: a .venv with the CPU build of torch, then ddeval in editable mode.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.ddeval-installed
TORCH_SPEC ?= torch==2.13.0
DEMO_DIR ?= data/synthetic-mini
# two pytest workers share the 2 cores (tests/conftest.py: one torch thread each); TEST_WORKERS=0 runs in one process
TEST_WORKERS ?= 2

# The .venv and this tree are make's: Python may cache bytecode in them (__pycache__, gitignored) even where the
# environment says otherwise; without the cache every `ddeval` and test process compiles what it imports again (torch,
# numpy, matplotlib, the devkit, diffusers: ~16 CPU-s per process)
unexport PYTHONDONTWRITEBYTECODE
define WARM_IMPORTS
import importlib, pkgutil, imageio, pytest, xdist, torch._dynamo, ddeval, ddeval_plugins
for package in (ddeval, ddeval_plugins):
    for module in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
        if not module.name.endswith("__main__"):
            importlib.import_module(module.name)
endef
export WARM_IMPORTS

.PHONY: setup demo test lint clean

setup: $(STAMP)

$(STAMP): setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@# pip >= 21.3 installs a pyproject package in editable mode (PEP 660); an older one is upgraded first
	$(PY) -c "import sys, pip; sys.exit(tuple(map(int, pip.__version__.split('.')[:2])) < (21, 3))" 2>/dev/null \
		|| $(PY) -m pip install --quiet --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet --no-compile "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet --no-compile -e ".[dev,video]"
	@# bytecode of what ddeval runs on, written by importing it: every module of ddeval and its plugins (and so
	@# torch, numpy, the devkit, ...), torch._dynamo (the optimizers import it) and the test runner. With pip's own
	@# and the torch check's, the set-up caches about 3,600 of the .venv's 12,600 files in a third of the CPU of
	@# compiling them all; anything else is cached when first imported
	$(PY) -c "$$WARM_IMPORTS"
	touch $(STAMP)

demo: setup
	$(VENV)/bin/ddeval demo --data $(DEMO_DIR)

test: setup
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=15

lint: setup
	$(VENV)/bin/ruff check ddeval plugins tests tools

clean:
	rm -rf $(VENV) build *.egg-info
