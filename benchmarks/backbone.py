"""Backbone forward latency and throughput, compile time apart from steady state.

    python benchmarks/backbone.py --size tiny --resolution 392x518 --frames 5 --batch 1
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).parent))
from common import report, time_compiled

from unipr3d_jax import init_backbone, preset
from unipr3d_jax.config import PRESETS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", choices=sorted(PRESETS), default="tiny")
    parser.add_argument("--resolution", default="392x518", help="HxW, multiples of 14")
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--attention", choices=["default", "xla", "cudnn"], default="default")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--name", help="JSON name under benchmarks/results (default from the settings)")
    args = parser.parse_args()
    height, width = (int(v) for v in args.resolution.split("x"))
    implementation = None if args.attention == "default" else args.attention
    config = preset(args.size, attention_implementation=implementation)
    model, variables = init_backbone(config, jax.random.key(0))
    images = jax.random.uniform(jax.random.key(1), (args.batch, args.frames, height, width, 3), jnp.float32)
    compiled, compile_s, times = time_compiled(lambda v, x: model.apply(v, x)["layers"], (variables, images),
                                               args.repeats)
    latency = statistics.median(times)
    flops = (compiled.cost_analysis() or {}).get("flops") if hasattr(compiled, "cost_analysis") else None
    row = {
        "size": args.size, "params_M": sum(x.size for x in jax.tree.leaves(variables)) / 1e6,
        "resolution": args.resolution, "frames": args.frames, "batch": args.batch, "dtype": "float32",
        "attention": args.attention, "compile_s": compile_s, "latency_ms": latency * 1e3,
        "min_ms": min(times) * 1e3, "frames_per_s": args.batch * args.frames / latency,
        "gflop": flops / 1e9 if flops else None,
    }
    name = args.name or f"backbone_{args.size}_{args.resolution}_s{args.frames}_b{args.batch}_{args.attention}"
    report(name, [row], list(row))


if __name__ == "__main__":
    main()
