# Quick start:  make demo   |   make test
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO_OUT ?= demo_out

.PHONY: demo test test-compat docs lint bench clean venv

$(STAMP): pyproject.toml constraints/pinned.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints/pinned.txt -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m jaxfusion demo --out $(DEMO_OUT)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup --no-loadscope-reorder tests

# The bottom of the declared jax range, and the fast path switched off: a smoke subset each
# (CI runs this after `make test`).  The lowest jax gets a plain `pip install .` of its own.
SMOKE := tests/test_fast_path.py tests/test_ekf.py tests/test_eks.py tests/test_online.py \
         tests/test_compilation.py tests/test_robot.py tests/test_monte_carlo.py
LOW_VENV := .venv-lowest
$(LOW_VENV)/.installed: pyproject.toml constraints/lowest.txt
	test -x $(LOW_VENV)/bin/python || $(PYTHON) -m venv $(LOW_VENV)
	$(LOW_VENV)/bin/python -m pip install -q --upgrade pip
	$(LOW_VENV)/bin/python -m pip install -q -c constraints/lowest.txt . pytest pytest-xdist scipy pykalman
	touch $@

test-compat: $(STAMP) $(LOW_VENV)/.installed
	$(LOW_VENV)/bin/python -m pip install -q --no-deps --force-reinstall .
	cd tests && ../$(LOW_VENV)/bin/python -m pytest -q -n 2 -p no:cacheprovider $(SMOKE:tests/%=%)
	JAXFUSION_ONE_KERNEL=0 $(PY) -m pytest -q -n 2 $(SMOKE)

# The documentation site in site/ (strict: a broken reference fails), notebooks executed.
docs: $(STAMP)
	JAXFUSION_DOCS_EXECUTE=true $(PY) -m mkdocs build --strict -d site

lint: $(STAMP)
	$(VENV)/bin/ruff check jaxfusion tests benchmarks

# Peers for the benchmarks.  dynamax pins an older jax, so it lives in its own venv and the
# benchmarks call it in a subprocess; `particles` goes into the main venv without its pinned
# dependencies (it asks for numpy<2 but runs with ours), plus the two it imports: numba, joblib.
REF_VENV := .venv-ref
$(REF_VENV)/.installed:
	test -x $(REF_VENV)/bin/python || $(PYTHON) -m venv $(REF_VENV)
	$(REF_VENV)/bin/python -m pip install -q --upgrade pip
	$(REF_VENV)/bin/python -m pip install -q dynamax
	touch $@

bench: $(STAMP) $(REF_VENV)/.installed
	$(PY) -m pip install -q numba joblib
	$(PY) -m pip install -q --no-deps particles
	for f in benchmarks/*.py; do $(PY) $$f || exit 1; done

clean:
	rm -rf $(VENV) $(REF_VENV) $(LOW_VENV) $(DEMO_OUT) .pytest_cache
