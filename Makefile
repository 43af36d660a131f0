# Commands on a fresh machine (Python >= 3.11 and pip):
#   make demo   set up a virtual environment and calibrate the bundled sample images
#   make test   set up the same environment and run the test suite
#   make lint   ruff: style, imports, McCabe complexity (limit in pyproject.toml); .ci/run runs it first
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# Small LAPACK calls are 50-1800x slower with multi-threaded OpenBLAS on small machines.
export OPENBLAS_NUM_THREADS := 1

.PHONY: demo test bench lint clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/jaxcal calibrate data/opencv_left_chessboard/images --board 9x6 --square 0.025 --out demo_out

# one pytest worker per core, each test file on one worker (its module fixtures computed once)
test: $(VENV)/.installed
	$(PY) -m pytest -q -n auto --dist loadfile

bench: $(VENV)/.installed
	$(PY) benchmarks/bench_calibrate.py --quick

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check jaxcal tests benchmarks

clean:
	rm -rf $(VENV) demo_out .pytest_cache
