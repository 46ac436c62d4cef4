# Set-up-and-go targets. Each creates (or reuses) the virtual environment in $(VENV) and installs what it
# needs, system packages included.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_DIR ?= demo

.PHONY: setup demo test bench lint clean

$(STAMP): pyproject.toml tools/install_system_deps.sh
	bash tools/install_system_deps.sh
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rrto-slam synth --out $(DEMO_DIR)/sample --frames 30 --width 160 --height 120 --seed 0 --overwrite
	$(VENV)/bin/rrto-slam track $(DEMO_DIR)/sample --out $(DEMO_DIR)/run --overwrite

# one test file per worker, a worker per core: the module-scoped fixtures (a local Ray instance, rendered
# sequences) are made once, and a test's single-threaded stretches overlap another's
test: $(STAMP)
	$(PY) -m pytest -q -n auto --dist loadfile

bench: $(STAMP)
	$(PY) tools/bench_render.py

lint: $(STAMP)
	$(VENV)/bin/ruff check rrto_slam tools tests

clean:
	rm -rf $(DEMO_DIR) .pytest_cache
