# Everything a fresh machine needs: system libraries for open3d, a venv, the package.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
EXTRAS ?= dev,gicp,train

.PHONY: setup syslibs test serve lint clean

setup: syslibs $(STAMP)

# open3d loads libusb-1.0, libGL and libEGL at import; install them when missing.
syslibs:
	@bash scripts/ensure_syslibs.sh

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) on PATH"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[$(EXTRAS)]"
	touch $(STAMP)

test: setup
	$(VENV)/bin/ruff check service export tests bench
	$(PY) -m pytest tests

lint: setup
	$(VENV)/bin/ruff check service export tests bench

# The HTTP API on the shipped bundle (settings: AMR_* variables, see docs/API.md).
HOST ?= 127.0.0.1
PORT ?= 8000
serve: setup
	$(VENV)/bin/amr serve --bundle models/indoor --host $(HOST) --port $(PORT)

clean:
	rm -rf $(VENV) .pytest_cache
