# Everything a fresh machine needs: system libraries for open3d, a venv, the package.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
RUNTIME_STAMP := $(VENV)/.installed-runtime
EXTRAS ?= dev,classical,dask,gicp,train,formats

.PHONY: setup setup-runtime syslibs vendor test serve lint clean

# Everything (tests, training, export): the package with its extras.
setup: syslibs $(STAMP)

# What serving needs: the torch-free runtime alone (no train, dev, classical or gicp extra; so no
# open3d and none of the system libraries it loads).
setup-runtime: $(RUNTIME_STAMP)

# open3d loads libusb-1.0, libGL and libEGL at import, and the browser tests drive Chromium;
# install them when missing.
syslibs:
	@bash scripts/ensure_syslibs.sh

# The viewer's JavaScript from npm (pinned in service/api/viewer/package-lock.json) into
# service/api/viewer/static/vendor/; its output is committed, so no install needs npm.
vendor:
	@bash scripts/vendor_viewer.sh

# The venv itself (pip upgraded once); both installs below start from it.
$(PY):
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) on PATH"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e ".[$(EXTRAS)]"
	touch $(STAMP) $(RUNTIME_STAMP)

$(RUNTIME_STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e .
	touch $(RUNTIME_STAMP)

test: setup
	$(VENV)/bin/ruff check service export tests bench
	$(PY) -m pytest tests

lint: setup
	$(VENV)/bin/ruff check service export tests bench

# The HTTP API on the shipped bundle (settings: AMR_* variables, see docs/API.md).
HOST ?= 127.0.0.1
PORT ?= 8000
serve: setup-runtime
	$(VENV)/bin/amr serve --bundle models/indoor --host $(HOST) --port $(PORT)

clean:
	rm -rf $(VENV) .pytest_cache
