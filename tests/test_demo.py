"""`python -m unipr3d_jax.demo` end to end on a small world, with a few training steps of configs/demo.py."""

import json
from pathlib import Path

from unipr3d_jax.demo import main as demo_main

DEMO_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "demo.py"


def test_demo_evaluates_trains_and_evaluates(tmp_path, capsys):
    config = tmp_path / "short_demo.py"
    config.write_text(f"""
from unipr3d_jax.config_files import load_config_file


def get_config():
    c = load_config_file({str(DEMO_CONFIG)!r})
    c.max_steps, c.checkpoint.every_steps = 3, 2
    c.data.cities = c.data.cities[:3]
    c.mining.pool_size = 16
    c.mesh.devices = 4  # of the 8 simulated ones: the batch of 4 split 4 ways
    return c
""")
    workdir = tmp_path / "demo"
    assert demo_main(["--config", str(config), "--workdir", str(workdir), "--train-frames", "16", "--val-frames", "24",
                      "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "| sequence of 5 | untrained |" in out and "| single frame | trained |" in out
    results = json.loads((workdir / "results.json").read_text())
    for table in ("before", "after"):
        single, sequence = results[table]["single frame"], results[table]["sequence of 5"]
        assert single["num_queries"] == 2 * 24 and sequence["num_queries"] == 2 * 20  # held-out cph and sf
        assert all(0.0 <= m[f"R@{k}"] <= 100.0 for m in (single, sequence) for k in (1, 5, 10))
        assert sequence["R@10"] >= sequence["R@1"]
    assert (workdir / "train" / "model").is_dir()
    steps = sorted(int(p.name) for p in (workdir / "train" / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [2, 3]
    report = json.loads((workdir / "train" / "model" / "provenance.json").read_text())
    assert report["step"] == 3
