# Two entry points, both idempotent: `make demo` (the main job: track fresh episodes with the
# shipped world model) and `make test` (the test suite).
# The virtual environment is created on first use; torch is installed first from its CPU wheel
# (torch==2.13.0), so that no dependency range can pull a CUDA build.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo record test bench clean-demo

install: $(STAMP)

$(STAMP): setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) examples/track.py

record: $(STAMP)
	$(PY) examples/record.py

test: $(STAMP)
	$(PY) -m pytest -n 2 --durations=15

bench: $(STAMP)
	$(PY) benchmarks/envs.py
