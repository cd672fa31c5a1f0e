# Two entry points for a fresh Debian machine (see README):
#   make quickstart   set everything up, then run the main job on the CPU default
#   make test         set everything up, then run the test suite
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
# torch first and pinned: an unpinned torch pulls a multi-GB CUDA build on a CPU machine.
TORCH_SPEC ?= torch==2.13.0
EXTRAS ?= dev,genesis,ray
APT_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libglu1-mesa libosmesa6 libusb-1.0-0
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
PYTEST_ARGS ?=
# pytest-xdist processes for `make test`; each gets 2 // workers torch threads (tests/conftest.py).
# Measured on the 2-core machine, the same hour: 690 s on one process, 528 s on two (session 59).
PYTEST_WORKERS ?= 2

.PHONY: setup system-deps venv quickstart test lint bench bench-peers clean

system-deps:
	@if command -v apt-get >/dev/null; then \
	  missing=$$(for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	  if [ -n "$$missing" ]; then \
	    echo "installing system packages: $$missing"; \
	    $(SUDO) apt-get update -q && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -q $$missing; \
	  fi; \
	else echo "apt-get not found: install $(APT_PACKAGES) by hand"; fi

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q "$(TORCH_SPEC)"
	$(PIP) install -q -e ".[$(EXTRAS)]"
	touch $@

venv: $(VENV)/.installed

setup: system-deps venv

quickstart: setup
	$(VENV)/bin/deformnet-rl train task=pinch preset=cpu $(ARGS)

test: setup
	$(PY) -m pytest -n $(PYTEST_WORKERS) $(PYTEST_ARGS)

lint: setup
	$(VENV)/bin/ruff check deformnet_rl envs recipes benchmarks tests scripts examples

# The peer planners of benchmarks/planners.py --peers (mbrl-lib's and pytorch_icem's iCEM). --no-deps: both
# would otherwise pull an unpinned torch (a CUDA build) and gym; what they need at run time is listed here.
bench-peers: setup
	$(PIP) install -q --no-deps mbrl==0.2.0 termcolor pytorch_icem==0.1.0 colorednoise arm-pytorch-utilities pytorch-seed

bench: setup
	for b in benchmarks/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache *.egg-info
