"""`python -m unipr3d_jax.demo` end to end on a small world, with 30 training steps of configs/demo.py: enough for the
loss to fall and the recall to rise, which a trainer that does not learn would not give."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jax_processes import jax_process_env
from unipr3d_jax.training.metrics_log import read_metrics

pytestmark = pytest.mark.slow

DEMO_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "demo.py"


def test_demo_evaluates_trains_and_evaluates(tmp_path):
    config = tmp_path / "short_demo.py"
    config.write_text(f"""
from unipr3d_jax.config_files import load_config_file


def get_config():
    c = load_config_file({str(DEMO_CONFIG)!r})
    c.max_steps, c.checkpoint.every_steps, c.log_every_steps = 30, 10, 1
    c.data.cities = c.data.cities[:3]
    c.mining.pool_size = 16
    c.mesh.devices = 4  # the batch of 4 split 4 ways
    return c
""")
    workdir = tmp_path / "demo"
    finished = subprocess.run([sys.executable, "-m", "unipr3d_jax.demo", "--config", str(config), "--workdir",
                               str(workdir), "--train-frames", "16", "--val-frames", "24", "--workers", "1"],
                              env=jax_process_env(4), capture_output=True, text=True, timeout=900)
    assert finished.returncode == 0, finished.stderr[-3000:]
    out = finished.stdout
    assert "| sequence of 5 | untrained |" in out and "| single frame | trained |" in out
    results = json.loads((workdir / "results.json").read_text())
    for table in ("before", "after"):
        single, sequence = results[table]["single frame"], results[table]["sequence of 5"]
        assert single["num_queries"] == 2 * 24 and sequence["num_queries"] == 2 * 20  # held-out cph and sf
        assert all(0.0 <= m[f"R@{k}"] <= 100.0 for m in (single, sequence) for k in (1, 5, 10))
        assert sequence["R@10"] >= sequence["R@1"]
    # What training did (on the development machine: loss 0.28 -> 0.20 over the first and last 10 steps, sequence
    # R@1 30.0 -> 42.5, single-frame R@1 16.7 -> 33.3; deterministic on one machine, not across CPUs).
    losses = [r["loss"] for r in read_metrics(workdir / "train")]
    assert len(losses) == 30 and np.mean(losses[-10:]) < 0.9 * np.mean(losses[:10]), losses
    assert results["after"]["sequence of 5"]["R@1"] > results["before"]["sequence of 5"]["R@1"]
    steps = sorted(int(p.name) for p in (workdir / "train" / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [10, 20, 30]
    report = json.loads((workdir / "train" / "model" / "provenance.json").read_text())
    assert report["step"] == 30
