"""The whole system on a fresh machine: generate a street world in the MSLS format, evaluate an untrained UniPR-3D,
train it on sequences of 5 (configs/demo.py), evaluate it again, and print both tables.

    python -m unipr3d_jax.demo [--config demo] [--workdir runs/demo]       # or unipr3d-demo

Evaluation uses the MSLS val protocol on the held-out cities (cph, sf): day database, queries from a traversal
under other conditions (night, autumn, rain, winter, dusk), positives within 25 m. A second call reuses the world
and resumes (or reuses) the training run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import jax

from unipr3d_jax import compile_cache
from unipr3d_jax.cli import image_size, location_argument, positive_int
from unipr3d_jax.config_files import load_config_file
from unipr3d_jax.data import msls, synthetic
from unipr3d_jax.data.registry import load_dataset
from unipr3d_jax.evaluation import evaluate_places
from unipr3d_jax.inference import Describer

CONFIG = "demo"  # the packaged configs/demo.py
TABLE_KS = (1, 5, 10)


def ensure_world(root: Path, train_cities, train_frames: int, val_frames: int, render_hw, workers: int) -> None:
    """The MSLS-format world under root (train_val/<city>), generated once: short traversals of many training
    cities, long ones of the validation cities (their streets drawn from other seeds)."""
    if (root / "train_val").is_dir():
        return
    print(f"generating the street world in {root}: {len(train_cities)} training cities of {train_frames} frames, "
          f"{len(msls.VAL_CITIES)} validation cities of {val_frames} frames per traversal")
    staging = root.with_name(root.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    synthetic.write_msls(staging, cities=train_cities, frames=train_frames, sequence_length=max(5, train_frames // 2),
                         size_hw=render_hw, seed=0, workers=workers)
    synthetic.write_msls(staging, cities=msls.VAL_CITIES, frames=val_frames, sequence_length=30, size_hw=render_hw,
                         seed=1000, workers=workers)
    staging.rename(root)


def recalls(model, variables, data_root: Path, size_hw, batch_size: int) -> dict:
    """Single-frame and 5-frame Recall@k on the MSLS val cities of the world."""
    describer = Describer(model, variables, batch_size=batch_size)
    return {name: evaluate_places(describer, load_dataset("msls_val_seq", data_root, length), size_hw,
                                  TABLE_KS)["metrics"]
            for name, length in (("single frame", 1), ("sequence of 5", 5))}


def format_tables(before: dict, after: dict) -> str:
    lines = ["| evaluation | model | " + " | ".join(f"R@{k}" for k in TABLE_KS) + " | queries | database |",
             "|---|---|" + "---|" * (len(TABLE_KS) + 2)]
    for name in before:
        for label, table in (("untrained", before), ("trained", after)):
            m = table[name]
            lines.append(f"| {name} | {label} | " + " | ".join(f"{m[f'R@{k}']:.1f}" for k in TABLE_KS)
                         + f" | {m['num_queries']} | {m['num_database']} |")
    return "\n".join(lines)


def _local_folder(text: str) -> Path:
    """The demo renders, trains and evaluates in a local folder: a URL is refused (argparse names the option)."""
    if "://" in text:
        raise argparse.ArgumentTypeError(f"{text}: the demo works in a local folder")
    return location_argument(text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m unipr3d_jax.demo", description=__doc__.split("\n")[0])
    parser.add_argument("--config", default=CONFIG,
                        help="training config: a file or a packaged recipe's name (default: demo, configs/demo.py)")
    parser.add_argument("--workdir", type=_local_folder, default=Path("runs/demo"), help="a local folder")
    parser.add_argument("--train-frames", type=positive_int, default=40, help="frames per traversal of a training city")
    parser.add_argument("--val-frames", type=positive_int, default=120,
                        help="frames per traversal of a validation city")
    parser.add_argument("--world-image-size", type=image_size, default=(112, 140), metavar="HxW",
                        help="height x width of the generated world's images (default 112x140)")
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1, help="rendering processes")
    args = parser.parse_args(argv)
    from unipr3d_jax import load_unipr3d
    from unipr3d_jax.training.loop import INTERRUPTED, train
    from unipr3d_jax.training.model_init import initial_model
    from unipr3d_jax.model import UniPR3D

    start = time.perf_counter()
    world = args.workdir / "world"
    config = load_config_file(args.config)
    config.workdir = str(args.workdir / "train")
    config.data.root = str(world / "msls")
    compile_cache.enable(config.compile_cache, "config.compile_cache")  # the run's, from the first compile on
    ensure_world(world / "msls", tuple(config.data.cities), args.train_frames, args.val_frames, args.world_image_size,
                 args.workers)
    size_hw, batch = tuple(config.data.image_size), config.validation.batch_size

    print("[1/3] evaluating the untrained model")
    model_config, variables = initial_model(config, jax.random.PRNGKey(config.seed + 1))  # what training starts from
    before = recalls(UniPR3D(model_config), variables, world, size_hw, batch)
    print("[2/3] training")
    exported = Path(config.workdir) / "model"
    if not exported.is_dir() and train(config)["status"] == INTERRUPTED:  # SIGTERM or Ctrl-C: saved, not exported
        print(f"training interrupted; run the demo again to resume it from {config.workdir}", file=sys.stderr)
        return 143
    print("[3/3] evaluating the trained model")
    model, variables = load_unipr3d(exported)
    after = recalls(model, variables, world, size_hw, batch)

    tables = format_tables(before, after)
    print(tables)
    (args.workdir / "results.json").write_text(json.dumps({"before": before, "after": after}, indent=2) + "\n")
    print(f"done in {time.perf_counter() - start:.0f} s; results in {args.workdir / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
