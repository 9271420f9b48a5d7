# Two commands on a fresh machine: `make demo` and `make test`. Both create .venv and install the project first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo test bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

demo: $(VENV)/.installed
	$(PY) -m unipr3d_jax.demo --workdir runs/demo

test: $(VENV)/.installed
	$(PY) -m pytest -q -n 2 --dist loadfile

bench: $(VENV)/.installed
	$(PY) benchmarks/backbone.py --size tiny --resolution 70x98 --frames 3 --batch 2 --repeats 10
	$(PY) benchmarks/backbone.py --size tiny
	$(PY) benchmarks/backbone.py --size base --resolution 196x252 --frames 2 --repeats 3
	$(PY) benchmarks/descriptor.py --frames 1 --batch 4
	$(PY) benchmarks/descriptor.py --frames 5 --batch 1
	$(PY) benchmarks/sinkhorn.py
	$(PY) benchmarks/input_pipeline.py
	$(PY) benchmarks/search.py

clean:
	rm -rf $(VENV) runs
