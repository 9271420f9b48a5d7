# Two commands on a fresh machine: `make demo` and `make test`. Both create .venv and install the project first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo test test-fast bench tables clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

demo: $(VENV)/.installed
	$(PY) -m unipr3d_jax.demo --workdir runs/demo

test: $(VENV)/.installed
	$(PY) -m pytest -q -n 2 --dist loadfile

# Everything but the tests marked slow: the edit-test loop (under 4 minutes on 2 cores).
test-fast: $(VENV)/.installed
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not slow"

bench: $(VENV)/.installed
	$(PY) benchmarks/backbone.py --preset tiny --image-size 70x98 --frames 3 --batch-size 2 --repeats 10
	$(PY) benchmarks/backbone.py --preset tiny
	$(PY) benchmarks/backbone.py --preset base --image-size 196x252 --frames 2 --repeats 3
	$(PY) benchmarks/descriptor.py --frames 1 --batch-size 4
	$(PY) benchmarks/descriptor.py --frames 5 --batch-size 1
	$(PY) benchmarks/sinkhorn.py
	$(PY) benchmarks/input_pipeline.py
	$(PY) benchmarks/search.py

# benchmarks/README.md's tables from benchmarks/results/*.json
tables: $(VENV)/.installed
	$(PY) benchmarks/tables.py

clean:
	rm -rf $(VENV) runs
