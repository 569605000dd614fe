# LiveMap: `make demo` and `make test` are the quick start (README). Both set everything up first.
VENV ?= .venv
PY := $(VENV)/bin/python
SYSTEM_PYTHON ?= python3
EXTRAS ?= vehicle,edge,sim,train,dev
# pyrealsense2 needs libusb; moderngl's headless EGL backend needs Mesa (llvmpipe renders on the CPU).
DEBIAN_PACKAGES := libusb-1.0-0 libegl1 libgl1 libgl1-mesa-dri

.PHONY: setup system-packages demo test bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@$(MAKE) --no-print-directory system-packages
	$(SYSTEM_PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -e '.[$(EXTRAS)]'
	@touch $@

system-packages:
	@if ! command -v dpkg >/dev/null 2>&1; then \
	  echo "note: not a Debian system; make sure EGL/Mesa and libusb-1.0 are installed"; exit 0; fi; \
	missing=""; for p in $(DEBIAN_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ]; then \
	  echo "installing Debian packages:$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	else \
	  echo "missing Debian packages; run:  sudo apt-get install -y$$missing"; exit 1; \
	fi

demo: setup
	$(VENV)/bin/livemap demo --json out/demo/summary.json

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) bench/bench_trace_generation.py
	$(PY) bench/bench_stages.py
	$(PY) bench/bench_matching.py
	$(PY) bench/bench_runtime.py

clean:
	rm -rf $(VENV) .cache out
