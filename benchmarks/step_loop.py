"""Host work per training step: the tiny seq5 recipe's step loop (`training.loop.Run`, on a generated MSLS world)
against the same compiled step called back to back on one batch. The difference per step is what the loop adds:
reading and placing batches, fetching metrics, logging, guards. Rows from several checkouts of the code are kept
side by side in results/step_loop.json, one per --label (run them one after another on one idle machine):

    python benchmarks/step_loop.py --label after
    PYTHONPATH=/path/to/older/checkout python benchmarks/step_loop.py --label before
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).parent))
from common import RESULTS, report  # noqa: E402

import unipr3d_jax  # noqa: E402
from unipr3d_jax.config_files import load_config_file  # noqa: E402
from unipr3d_jax.data.synthetic import write_msls  # noqa: E402
from unipr3d_jax.training import loop  # noqa: E402

REPO = Path(__file__).parent.parent
SIZE = (56, 70)


def _code_commit() -> str:
    folder = Path(unipr3d_jax.__file__).parent
    done = subprocess.run(["git", "-C", str(folder), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(folder), "status", "--porcelain", "--", "."], capture_output=True,
                           text=True).stdout.strip()
    return (done.stdout.strip() or "unknown") + ("+changes" if dirty else "")


def _config(world: Path, workdir: Path, steps: int, log_every: int):
    config = load_config_file(f"{REPO / 'configs/seq5.py'}:tiny")
    config.model.backbone.update(depth=1, dino_depth=1)
    config.data.root, config.data.cities = str(world), ("trondheim",)
    config.workdir, config.mesh.devices, config.validation.dataset = str(workdir), 1, ""
    config.max_steps, config.log_every_steps, config.checkpoint.every_steps = steps, log_every, 10 * steps
    return config


def measure(world: Path, workdir: Path, windows: int, log_every: int) -> dict:
    """Seconds per step of the loop over `windows` whole logging windows after the first (compile), and of the
    compiled step alone over as many steps."""
    dispatched, compiled = [], {}
    compile_step = loop.compile_train_step

    def timed_compile(*args, **kwargs):
        step_fn = compile_step(*args, **kwargs)
        compiled["step"] = step_fn

        def timed(state, batch):
            dispatched.append(time.perf_counter())
            compiled["batch"] = batch
            return step_fn(state, batch)
        return timed

    loop.compile_train_step = timed_compile
    try:
        run = loop.Run(_config(world, workdir, log_every * (windows + 1) + 1, log_every))
        result = run.run()
        run.close()
    finally:
        loop.compile_train_step = compile_step
    # From the first dispatch after the first sync step to the first after the last: whole windows only.
    steps = log_every * windows
    loop_s = (dispatched[log_every * (windows + 1)] - dispatched[log_every]) / steps
    state, step_fn, batch = result["state"], compiled["step"], compiled["batch"]
    state, metrics = step_fn(state, batch)
    jax.block_until_ready(metrics)
    start = time.perf_counter()
    for _ in range(steps):
        state, metrics = step_fn(state, batch)
    jax.block_until_ready((state, metrics))
    alone_s = (time.perf_counter() - start) / steps
    return {"loop_ms": 1000 * loop_s, "step_alone_ms": 1000 * alone_s, "host_ms": 1000 * (loop_s - alone_s),
            "host_fraction": (loop_s - alone_s) / loop_s, "steps": steps, "log_every_steps": log_every}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--label", required=True, help="the row's name, e.g. before or after")
    parser.add_argument("--windows", type=int, default=3, help="logging windows timed")
    parser.add_argument("--log-every", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3, help="runs; the row gives their medians")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        world = Path(folder) / "msls"
        write_msls(world, cities=("trondheim",), frames=40, spacing=3.0, sequence_length=20, size_hw=SIZE)
        runs = [measure(world, Path(folder) / f"run{i}", args.windows, args.log_every) for i in range(args.repeats)]
    row = {"label": args.label, "code": _code_commit(), "repeats": args.repeats,
           **{k: statistics.median(r[k] for r in runs) for k in ("loop_ms", "step_alone_ms", "host_ms",
                                                                  "host_fraction")},
           "steps": runs[0]["steps"], "log_every_steps": args.log_every}
    path = RESULTS / "step_loop.json"
    kept = {r["label"]: r for r in json.loads(path.read_text())["results"]} if path.is_file() else {}
    kept[args.label] = row
    report("step_loop", list(kept.values()), ["label", "code", "loop_ms", "step_alone_ms", "host_ms",
                                              "host_fraction", "steps"])


if __name__ == "__main__":
    main()
