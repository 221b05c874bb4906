# Two entry points for a fresh machine: `make demo` (the main job) and `make test` (the whole suite).
# Both create .venv, install torch first (TORCH, from TORCH_INDEX when given), then the package with
# its dev extra, at the versions of the lock (LOCK): what the suite last passed with. On Linux the stock
# package index resolves torch to the CUDA build and its nvidia packages (GBs);
# TORCH_INDEX=https://download.pytorch.org/whl/cpu gets the CPU build.
#
# Upgrades: `make test-latest` installs the newest releases pyproject.toml's ranges admit into
# .venv-latest (no lock) and runs the suite there; when it passes, `make lock` writes the lock from it.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH ?= torch==2.13.0
TORCH_INDEX ?=
TORCH_SPEC := $(TORCH)$(if $(TORCH_INDEX), --index-url $(TORCH_INDEX))
# `make setup LOCK=` resolves within pyproject.toml's ranges instead of installing the lock.
LOCK ?= requirements/constraints.txt
LATEST ?= .venv-latest
# The lock applies when TORCH is the torch it locks; another TORCH (`make setup TORCH=torch==2.14.1`)
# resolves freely, since the lock's versions of torch's own dependencies are those of its torch.
LOCKED_TORCH := $(shell sed -n 's/^torch==//p' $(LOCK) 2>/dev/null)
USE_LOCK := $(if $(LOCK),$(if $(filter torch==$(LOCKED_TORCH),$(TORCH)),yes))
PIN := $(if $(USE_LOCK), -c $(LOCK))
# A torch from TORCH_INDEX comes without its dependencies; the next step takes them from the stock index.
TORCH_INSTALL = "$(TORCH)"$(if $(TORCH_INDEX), --index-url "$(TORCH_INDEX)" --no-deps,$(PIN))

.PHONY: setup demo test lint typecheck test-latest lock clean FORCE

# The torch requirement and lock the venv was set up with: rewritten only when they change, so that
# `make setup TORCH=...` or `LOCK=` on an existing venv installs again.
$(VENV)/.torch: FORCE
	@mkdir -p $(VENV)
	@echo '$(TORCH_SPEC) lock=$(USE_LOCK)' | cmp -s - $@ || echo '$(TORCH_SPEC) lock=$(USE_LOCK)' > $@

# With the lock: the interpreter must be the lock's Python; pip and setuptools are the locked ones (the
# package is built with the venv's setuptools, not a newest one in an isolated build environment); after
# the install, the environment must equal the lock.
$(VENV)/.installed: pyproject.toml $(VENV)/.torch $(if $(USE_LOCK),$(LOCK))
	$(PYTHON) -m venv $(VENV)
	$(if $(USE_LOCK),$(PY) requirements/lock.py python $(LOCK))
	$(PY) -m pip install -q --upgrade pip$(PIN)
	$(PY) -m pip install -q $(TORCH_INSTALL)
	$(if $(USE_LOCK),$(PY) -m pip install -q setuptools$(PIN))
	$(PY) -m pip install -q$(if $(USE_LOCK), --no-build-isolation) -e ".[dev]"$(PIN)
	$(if $(USE_LOCK),$(PY) requirements/lock.py check $(LOCK))
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(VENV)/bin/tp demo

lint: setup
	$(VENV)/bin/ruff check .

# mypy at its default strictness over registry/, constraints/ and tp_plugin/ ([tool.mypy] in pyproject.toml)
typecheck: setup
	$(PY) -m mypy

# ruff, then mypy, then the whole suite, one pytest-xdist worker per core (worksteal: a worker that runs out
# takes tests queued on the other, so the long trainer and export tests do not end the run on one core)
PYTEST_WORKERS ?= auto
test: setup lint typecheck
	$(PY) -m pytest -n $(PYTEST_WORKERS) --dist worksteal

# The step before refreshing the lock: a fresh $(LATEST) with the newest releases (no lock), what differs
# from the lock, then ruff, mypy and the suite there. A release that breaks something fails here only;
# torch stays the one TORCH names (`make test-latest TORCH=torch==2.14.1` tries another).
test-latest:
	rm -rf $(LATEST)
	$(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install -q --upgrade pip
	$(LATEST)/bin/python -m pip install -q "$(TORCH)"$(if $(TORCH_INDEX), --index-url "$(TORCH_INDEX)" --no-deps)
	echo '$(TORCH)' > $(LATEST)/torch.txt
	$(LATEST)/bin/python -m pip install -q --upgrade --upgrade-strategy eager -e ".[dev]" -c $(LATEST)/torch.txt
	$(LATEST)/bin/python requirements/lock.py diff $(LOCK)
	$(LATEST)/bin/ruff check .
	$(LATEST)/bin/python -m mypy
	$(LATEST)/bin/python -m pytest -n $(PYTEST_WORKERS) --dist worksteal
	touch $(LATEST)/.passed

# Freeze the environment `make test-latest` passed in as the new lock (commit it with what it needed).
lock:
	@test -f $(LATEST)/.passed || { echo "make lock: $(LATEST) has not passed; run make test-latest first" >&2; exit 1; }
	$(LATEST)/bin/python requirements/lock.py write $(LOCK)

clean:
	rm -rf $(VENV) $(LATEST) build *.egg-info
