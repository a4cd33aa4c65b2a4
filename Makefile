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

# Until the HTTP service exists (issue 7), `serve` registers the bundled example
# pair with the best classical method and prints the result.
serve: setup
	$(VENV)/bin/amr register examples/bunny/source.npy examples/bunny/target.npy \
		--voxel-size 0.002 --gt examples/bunny/T_target_source.txt

clean:
	rm -rf $(VENV) .pytest_cache
