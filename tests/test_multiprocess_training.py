"""Training on two JAX processes (one CPU device each, jax.distributed over gloo) with cached mining and validation
during training gives the losses and exported parameters of one process with two devices within float32 rounding,
and its validation recalls (tests/manual/two_hosts.py, run here as a user would)."""

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).parent.parent


def test_two_processes_train_and_validate_like_one_process_with_two_devices(tmp_path):
    finished = subprocess.run([sys.executable, str(REPO / "tests" / "manual" / "two_hosts.py"), str(tmp_path)],
                              capture_output=True, text=True, timeout=900, check=False)
    assert finished.returncode == 0, (finished.stdout[-2000:], finished.stderr[-3000:])
    assert "same validation recalls: True" in finished.stdout, finished.stdout[-2000:]
