import atexit
import os
import shutil
import tempfile

# Before JAX initialises: 8 simulated CPU devices for sharding tests, after any flags given (the test workers
# inherit them already set). `XLA_FLAGS=--xla_cpu_max_isa=AVX make test-numerics` checks another CPU's code.
if "--xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
# One compilation cache for the whole run, inherited by the test workers, the training subprocesses and the notebook
# kernels: the same tiny programs compiled again elsewhere are read back instead (compiles dominate the suite).
# The Makefile's test targets name a folder kept between runs instead.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="unipr3d-jax-test-cache-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# The CPU backend only, also where the planner's TPU or GPU compilers are installed (their plugins would look for a
# device).
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")

from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")
# The folder the commands use under that cache (one per processor; train.py, eval.py, the demo, the place index):
# JAX's key for a program also holds the folder (XLA's autotuning cache lies in it), so only processes that share the
# folder share their programs.
from unipr3d_jax import compile_cache  # noqa: E402

compile_cache.enable(os.environ["JAX_COMPILATION_CACHE_DIR"], "JAX_COMPILATION_CACHE_DIR")

FIXTURES = Path(__file__).parent / "fixtures"


# The Makefile runs the suite on 2 workers a file at a time (--dist loadfile --no-loadscope-reorder, so in this
# order): the files that take about a minute or more go first, longest first (their times on 2026-12-21, 2 workers),
# and the short ones fill in around them instead of one worker finishing its last long file alone.
LONGEST_FIRST = ("test_training.py", "test_plan.py", "test_demo.py", "test_place_index.py",
                 "test_multiprocess_training.py", "test_notebooks.py", "test_multiprocess_place_index.py",
                 "test_export.py", "test_reliability.py", "test_unipr3d_parity.py", "test_unipr3d_properties.py",
                 "test_precision_and_remat.py", "test_train_step.py", "test_eval.py", "test_unipr3d_import.py",
                 "test_inference.py", "test_wheel.py", "test_eval_resume.py", "test_multiprocess_eval.py")


def pytest_collection_modifyitems(items):
    missing = [name for name in LONGEST_FIRST if not (Path(__file__).parent / name).is_file()]
    if missing:
        raise pytest.UsageError(f"tests/conftest.py: LONGEST_FIRST names files that do not exist: {missing}")
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the others keep their order


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return FIXTURES


@pytest.fixture(scope="session")
def gcs(tmp_path_factory):
    """A Cloud Storage server on 127.0.0.1 for this test process (tests/gcs_server.py)."""
    from gcs_server import running_server

    with running_server(tmp_path_factory.mktemp("gcs")) as server:
        yield server
