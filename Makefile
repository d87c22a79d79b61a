# Quick start:  make demo   |   make test
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO_OUT ?= demo_out

.PHONY: demo test lint bench clean venv
.PHONY: docs

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m jaxfusion demo --out $(DEMO_OUT)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup --no-loadscope-reorder tests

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
	rm -rf $(VENV) $(REF_VENV) $(DEMO_OUT) .pytest_cache
