# Two commands for a newcomer: `make demo` and `make test`. Each creates .venv and installs as needed.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: demo test bench lint clean

$(VENV)/.base: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $@

$(VENV)/.dev: pyproject.toml $(VENV)/.base
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

$(VENV)/.bench: pyproject.toml $(VENV)/.dev
	$(PY) -m pip install -q -e '.[dev,bench]'
	touch $@

demo: $(VENV)/.base
	$(PY) -m sfm_jax demo --out out

lint: $(VENV)/.dev
	$(VENV)/bin/ruff check .

# One BLAS thread per test worker: jax's CPU LAPACK calls go through scipy's OpenBLAS, whose threads
# collapse when two pytest workers share two cores.
test: lint
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -n 2 --dist loadfile

bench: $(VENV)/.bench
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis
