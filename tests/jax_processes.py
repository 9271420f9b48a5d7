"""The environment of the JAX processes the tests start (train.py, eval.py, the place index, the demo, two hosts).

They see `devices` CPU devices (XLA's default of one when None). They compile for speed of compiling, with the
flags the Makefile gives the suite (LLVM's lowest level, XLA's elemental fusion emitters): even the demo's 30 steps
and four evaluations take less time so than at XLA's default level. What they compute is compared with what other
such processes compute, or with the test's own results within a tolerance (another program either way), so the
flags decide no assertion. They leave out the test run's XLA_FLAGS, another CPU's ISA flag included: they run this
processor's code.
"""

import os

FAST_COMPILE = ["--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"]


def jax_process_env(devices: int | None = None, **variables: str) -> dict[str, str]:
    flags = FAST_COMPILE + ([f"--xla_force_host_platform_device_count={devices}"] if devices else [])
    return dict(os.environ, XLA_FLAGS=" ".join(flags), **variables)
