# Two commands on a fresh machine: `make demo` and `make test`. Both create .venv and install the project first, with
# the planner's TPU and GPU compilers (its tests compile for them; the pins follow jax, so the extras stay out of dev).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo test test-fast test-other-cpu bench tables clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,plan-tpu,plan-gpu]'
	touch $@

demo: $(VENV)/.installed
	$(PY) -m unipr3d_jax.demo --workdir runs/demo

# Compiling is most of the suite's time: the test runs keep their compiled programs in .cache/ for the next run (a
# clean clone, as CI's, starts empty), in a folder per processor, since JAX's cache key names the program, the
# versions and XLA's flags but not the CPU.
CPU_KEY := $(shell grep -m2 -E '^(model name|flags)' /proc/cpuinfo 2>/dev/null | sha1sum | cut -c1-12)
KEPT_PROGRAMS := JAX_COMPILATION_CACHE_DIR=$(CURDIR)/.cache/jax-tests/$(CPU_KEY)

# The suite compiles for speed of compiling: at LLVM's lowest optimisation level, and with XLA's older elemental
# emitters for fusions instead of its MLIR fusion emitters (each takes about a third off a compile). XLA's HLO passes
# are those users run; the machine code may round differently in the last bits. The numerical tests run once more
# with XLA's defaults (test-other-cpu). tests/jax_processes.py gives the processes the tests start the same flags.
SUITE_FLAGS := XLA_FLAGS="$(XLA_FLAGS) --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"

# Two workers, a file each at a time, in the order tests/conftest.py gives (longest first; xdist would reorder them
# by their number of tests).
PYTEST_2_WORKERS := -q -n 2 --dist loadfile --no-loadscope-reorder

# The suite, then its numerical part once more with XLA generating code for an older CPU.
test: $(VENV)/.installed
	$(KEPT_PROGRAMS) $(SUITE_FLAGS) $(PY) -m pytest $(PYTEST_2_WORKERS)
	$(MAKE) --no-print-directory test-other-cpu

# Everything but the tests marked slow: the edit-test loop (docs/development.md gives its time on each machine).
test-fast: $(VENV)/.installed
	$(KEPT_PROGRAMS) $(SUITE_FLAGS) $(PY) -m pytest $(PYTEST_2_WORKERS) -m "not slow"

# The fixtures, the parity, the model directory, the export and the equivalences with XLA's code for another
# instruction set (AVX by default; OTHER_ISA=SSE4_2 for the oldest): results must not depend on the processor.
OTHER_ISA ?= AVX
NUMERICAL_TESTS := tests/test_backbone_parity.py tests/test_unipr3d_parity.py tests/test_heads.py \
	tests/test_optimal_transport.py tests/test_losses.py tests/test_attention.py tests/test_model_dir.py \
	tests/test_export.py tests/test_unipr3d_import.py tests/test_precision_and_remat.py tests/test_retrieval.py \
	tests/test_projection.py tests/test_sharded_search.py tests/test_approximate.py
test-other-cpu: $(VENV)/.installed
	$(KEPT_PROGRAMS) XLA_FLAGS=--xla_cpu_max_isa=$(OTHER_ISA) $(PY) -m pytest $(PYTEST_2_WORKERS) -m "not slow" $(NUMERICAL_TESTS)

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
	rm -rf $(VENV) runs .cache
