# Two entry points for a fresh machine: `make demo` (the main job) and `make test` (the whole suite).
# Both create .venv, install torch first (TORCH, from TORCH_INDEX when given), then the package with
# its dev extra. On Linux the stock package index resolves torch to the CUDA build and its nvidia
# packages (GBs); TORCH_INDEX=https://download.pytorch.org/whl/cpu gets the CPU build.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH ?= torch==2.13.0
TORCH_INDEX ?=
TORCH_SPEC := $(TORCH)$(if $(TORCH_INDEX), --index-url $(TORCH_INDEX))

.PHONY: setup demo test lint typecheck clean FORCE

# The torch requirement the venv was set up with: rewritten only when TORCH or TORCH_INDEX change,
# so that `make setup TORCH=...` on an existing venv installs that torch.
$(VENV)/.torch: FORCE
	@mkdir -p $(VENV)
	@echo '$(TORCH_SPEC)' | cmp -s - $@ || echo '$(TORCH_SPEC)' > $@

$(VENV)/.installed: pyproject.toml $(VENV)/.torch
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"$(if $(TORCH_INDEX), --index-url "$(TORCH_INDEX)")
	$(PY) -m pip install -q -e ".[dev]"
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(VENV)/bin/tp demo

lint: setup
	$(VENV)/bin/ruff check .

# mypy at its default strictness over registry/, constraints/ and tp_plugin/ ([tool.mypy] in pyproject.toml)
typecheck: setup
	$(PY) -m mypy

# ruff, then mypy, then the whole suite
test: setup lint typecheck
	$(PY) -m pytest

clean:
	rm -rf $(VENV) build *.egg-info
