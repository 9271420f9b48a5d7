"""The environment of the JAX processes the tests start (train.py, eval.py, the place index, the demo, two hosts).

They see `devices` CPU devices (XLA's default of one when None). They compile at LLVM's lowest optimisation level, as
the Makefile's test targets do, unless `fast_compile=False`: for a process that computes long enough to pay for
optimised code. What they compute is compared with what other such processes compute, or with the test's own results
within a tolerance (another program either way), so the level decides no assertion. They leave out the test run's
XLA_FLAGS, another CPU's ISA flag included: they run this processor's code.
"""

import os

FAST_COMPILE = "--xla_backend_optimization_level=0"


def jax_process_env(devices: int | None = None, fast_compile: bool = True, **variables: str) -> dict[str, str]:
    flags = ([FAST_COMPILE] if fast_compile else []) + (
        [f"--xla_force_host_platform_device_count={devices}"] if devices else [])
    return dict(os.environ, XLA_FLAGS=" ".join(flags), **variables)
