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

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return FIXTURES
