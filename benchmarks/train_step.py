"""The seq5 train step (semi-hard triplet loss, heads + LoRA, AdamW with accumulation): compile time, step latency,
images/s and the compiled step's memory, for a backbone size, resolution, precision and rematerialisation policy.

    python benchmarks/train_step.py --preset tiny --image-size 56x70 --frames 3 --queries 2 --negatives 3
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np
from ml_collections import ConfigDict

sys.path.insert(0, str(Path(__file__).parent))
from common import cost_and_memory, report

from unipr3d_jax.cli import image_size
from unipr3d_jax.config import HeadConfig, UniPR3DConfig, preset
from unipr3d_jax.model import UniPR3D, init_unipr3d
from unipr3d_jax.training.optimizer import learning_rate_schedule, make_optimizer, trainable_paths
from unipr3d_jax.sharding import global_batch, make_mesh, put_on_mesh
from unipr3d_jax.training.step import compile_train_step, loss_function, new_state

OPTIMIZER = ConfigDict(dict(learning_rate=1e-5, weight_decay=9.5e-9, b1=0.9, b2=0.999, eps=1e-8, schedule="linear",
                            end_factor=0.2, decay_steps=4000, warmup_epochs=0.5, total_steps=0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--image-size", default="56x70")
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--queries", type=int, default=2)
    parser.add_argument("--negatives", type=int, default=3)
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    parser.add_argument("--remat", nargs="+", default=["none", "full"])
    parser.add_argument("--small-heads", action="store_true", help="the tiny test heads instead of the real sizes")
    parser.add_argument("--scan", action="store_true", help="the layer pairs as one scanned block")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    height, width = image_size(args.image_size)
    heads = HeadConfig(num_clusters=8, cluster_dim=16, hidden_dim=32, token_hidden_dim=32, token_mid_dim=16,
                       token_post_hidden_dim=16, token_dim=16) if args.small_heads else HeadConfig()
    items = 1 + 2 + args.negatives
    images = np.random.default_rng(0).random((args.queries, items, args.frames, height, width, 3), np.float32)
    mesh = make_mesh(1)
    rows = []
    for dtype in args.dtypes:
        for remat in args.remat:
            config = UniPR3DConfig(preset(args.preset, lora_rank=8, compute_dtype=dtype, remat=remat,
                                                   scan_layers=args.scan), heads)
            _, variables = init_unipr3d(config, jax.random.key(0))
            optimizer = make_optimizer(OPTIMIZER, learning_rate_schedule(OPTIMIZER, 1), 4)
            paths = trainable_paths(variables, ("heads", "lora"))
            state = new_state(variables, optimizer, paths, 0)
            state = put_on_mesh(mesh, state)
            step = compile_train_step(mesh, state, model=UniPR3D(config), loss_fn=loss_function(
                ConfigDict(dict(name="semi_hard_triplet", margin=0.1)), 2), optimizer=optimizer, paths=paths)
            batch = global_batch(mesh, {"images": images})
            start = time.perf_counter()
            compiled = step.lower(state, batch).compile()
            compile_s = time.perf_counter() - start
            memory = compiled.memory_analysis()
            state, _ = compiled(state, batch)
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                state, metrics = compiled(state, batch)
                jax.block_until_ready(metrics)
                times.append(time.perf_counter() - start)
            latency = statistics.median(times)
            rows.append({"size": args.preset, "resolution": args.image_size, "frames": args.frames,
                         "sequences": args.queries * items, "dtype": dtype, "remat": remat, "scan": args.scan,
                         "compile_s": compile_s,
                         "step_ms": latency * 1e3, "images_per_s": images[:, :, :, 0, 0, 0].size / latency,
                         "temp_MB": getattr(memory, "temp_size_in_bytes", 0) / 2 ** 20,
                         **cost_and_memory(compiled, latency, dtype)})
    report(f"train_step_{args.preset}_{args.image_size}_S{args.frames}", rows, list(rows[0]))


if __name__ == "__main__":
    main()
