# Two commands for a newcomer: `make demo` and `make test`. Each creates .venv and installs as needed.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: demo test test-all docs bench lint typecheck clean clean-cache

$(VENV)/.pip:
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	touch $@

$(VENV)/.base: pyproject.toml $(VENV)/.pip
	$(PY) -m pip install -q -e .
	touch $@

# The dev set includes the docs extra (`make test` builds the docs): one pip call resolves and builds the
# editable wheel once, where a call per extra repeated both (about 30 s each on a slow index).
$(VENV)/.dev: pyproject.toml $(VENV)/.pip
	$(PY) -m pip install -q -e '.[dev,docs]'
	touch $(VENV)/.base $@

$(VENV)/.bench: pyproject.toml $(VENV)/.dev
	$(PY) -m pip install -q -e '.[dev,docs,bench]'
	touch $@

demo: $(VENV)/.base
	$(PY) -m sfm_jax demo --out out

lint: $(VENV)/.dev
	$(VENV)/bin/ruff check .

# pyright in basic mode over sfm_jax/ (configured in pyproject.toml [tool.pyright]; needs node, as in CI)
typecheck: $(VENV)/.dev
	$(VENV)/bin/pyright

# The documentation site (mkdocs-material, API reference from the docstrings, notebooks with their stored
# outputs) into site/; --strict turns every broken reference or docstring warning into an error.
docs: $(VENV)/.dev
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

# One BLAS thread per test worker: jax's CPU LAPACK calls go through scipy's OpenBLAS, whose threads
# collapse when two pytest workers share two cores. Compiled programs persist in ~/.cache/sfm_jax/test-jax
# (tests/conftest.py; $SFM_JAX_TEST_CACHE overrides it), so a second run, or a fresh clone, compiles little. Each xdist group is one test module, or one notebook
# re-execution (quick mode, tests/test_notebooks.py), sent longest first (tests/conftest.py). `make test` also
# type-checks (pyright) and builds the docs (strict); `make test-all` adds the tests marked slow. Both list
# the ten slowest tests at the end.
XDIST := -n 2 --dist loadgroup --no-loadscope-reorder --durations=10

# The checks before pytest run side by side (pyright and mkdocs are one thread each, so on two cores the
# docs build takes no time of its own); their outputs are not interleaved (--output-sync).
CHECKS := $(MAKE) --no-print-directory -j3 --output-sync=target lint typecheck docs

test: $(VENV)/.dev
	$(CHECKS)
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest $(XDIST)

test-all: $(VENV)/.dev
	$(CHECKS)
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest $(XDIST) -m ''

bench: $(VENV)/.bench
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) out site .pytest_cache .hypothesis

# The tests' compilation cache (tests/conftest.py), shared by every checkout of this user.
clean-cache:
	dir="$${SFM_JAX_TEST_CACHE:-$${XDG_CACHE_HOME:-$$HOME/.cache}/sfm_jax/test-jax}"; \
		if [ "$$dir" != 0 ]; then rm -rf "$$dir"; fi
