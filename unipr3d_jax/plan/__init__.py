"""Compile-only planning for accelerators (`python -m unipr3d_jax.plan`): targets, the run's programs, the
compiler's verdicts, the report."""
