"""Backbone forward latency and throughput, compile time apart from steady state.

    python benchmarks/backbone.py --preset tiny --image-size 392x518 --frames 5 --batch-size 1
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).parent))
from common import cost_and_memory, report, time_compiled

from unipr3d_jax import init_backbone, preset
from unipr3d_jax.cli import image_size
from unipr3d_jax.backbone import VGGTBackbone
from unipr3d_jax.config import PRESETS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    parser.add_argument("--image-size", default="392x518", help="HxW, multiples of 14")
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--attention", choices=["default", "xla", "cudnn", "blockwise", "splash"], default="default")
    parser.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32", help="compute dtype")
    parser.add_argument("--scan", action="store_true", help="the layer pairs as one scanned block")
    parser.add_argument("--compile-only", action="store_true",
                        help="only compile, from abstract shapes (no weights are allocated): compile time and memory")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--name", help="JSON name under benchmarks/results (default from the settings)")
    args = parser.parse_args()
    height, width = image_size(args.image_size)
    implementation = None if args.attention == "default" else args.attention
    config = preset(args.preset, attention_implementation=implementation, compute_dtype=args.dtype,
                    scan_layers=args.scan)
    shape = (args.batch_size, args.frames, height, width, 3)
    if args.compile_only:
        compile_only(config, shape, args)
        return
    model, variables = init_backbone(config, jax.random.key(0))
    images = jax.random.uniform(jax.random.key(1), shape, jnp.float32)
    compiled, compile_s, times = time_compiled(lambda v, x: model.apply(v, x)["layers"], (variables, images),
                                               args.repeats)
    latency = statistics.median(times)
    row = {
        "size": args.preset, "params_M": sum(x.size for x in jax.tree.leaves(variables)) / 1e6,
        "resolution": args.image_size, "frames": args.frames, "batch": args.batch_size, "dtype": args.dtype,
        "attention": args.attention, "scan": args.scan, "compile_s": compile_s, "latency_ms": latency * 1e3,
        "min_ms": min(times) * 1e3, "frames_per_s": args.batch_size * args.frames / latency,
        **cost_and_memory(compiled, latency, args.dtype),
    }
    settings = f"{args.preset}_{args.image_size}_s{args.frames}_b{args.batch_size}_{args.attention}_{args.dtype}"
    name = args.name or f"backbone_{settings}" + ("_scan" if args.scan else "")
    report(name, [row], list(row))


def compile_only(config, shape, args) -> None:
    import time

    model = VGGTBackbone(config)
    images = jax.ShapeDtypeStruct(shape, jnp.float32)
    variables = jax.eval_shape(model.init, jax.random.key(0), images)
    start = time.perf_counter()
    lowered = jax.jit(lambda v, x: model.apply(v, x)["layers"]).lower(variables, images)
    compiled = lowered.compile()
    memory = compiled.memory_analysis()
    row = {"size": args.preset, "resolution": args.image_size, "frames": args.frames, "batch": args.batch_size,
           "dtype": args.dtype, "attention": args.attention, "scan": args.scan, "compile_s": time.perf_counter() - start,
           "hlo_MB": len(lowered.as_text()) / 2**20,
           "temp_GiB": memory.temp_size_in_bytes / 2**30 if memory is not None else None}
    attention = "" if args.attention == "default" else f"_{args.attention}"  # default: the earlier files' names
    report(f"backbone_compile_{args.preset}_{args.image_size}_s{args.frames}_{args.dtype}{attention}"
           + ("_scan" if args.scan else ""), [row], list(row))


if __name__ == "__main__":
    main()
