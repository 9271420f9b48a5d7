"""UniPR-3D descriptor throughput: single images and sequences, compile time apart from steady state.

    python benchmarks/descriptor.py --preset tiny --image-size 392x518 --frames 1 --batch-size 4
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

from unipr3d_jax import HeadConfig, UniPR3DConfig, init_unipr3d, preset
from unipr3d_jax.cli import image_size
from unipr3d_jax.config import PRESETS
from unipr3d_jax.model import inference_form


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="tiny", help="backbone size; heads are full size")
    parser.add_argument("--image-size", default="392x518", help="HxW, multiples of 14")
    parser.add_argument("--frames", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--lora-rank", type=int, default=8)
    parser.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32", help="compute dtype")
    parser.add_argument("--attention", choices=["default", "xla", "cudnn", "blockwise", "splash"], default="default")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--name", help="JSON name under benchmarks/results (default from the settings)")
    args = parser.parse_args()
    height, width = image_size(args.image_size)
    implementation = None if args.attention == "default" else args.attention
    config = UniPR3DConfig(preset(args.preset, lora_rank=args.lora_rank, compute_dtype=args.dtype,
                                  attention_implementation=implementation), HeadConfig())
    model, variables = inference_form(*init_unipr3d(config, jax.random.key(0)))  # as the Describer runs it
    images = jax.random.uniform(jax.random.key(1), (args.batch_size, args.frames, height, width, 3), jnp.float32)
    compiled, compile_s, times = time_compiled(model.apply, (variables, images), args.repeats)
    latency = statistics.median(times)
    row = {
        "backbone": args.preset, "params_M": sum(x.size for x in jax.tree.leaves(variables)) / 1e6,
        "lora_rank": args.lora_rank, "resolution": args.image_size, "frames": args.frames, "batch": args.batch_size,
        "dtype": args.dtype, "attention": args.attention, "compile_s": compile_s, "latency_ms": latency * 1e3,
        "images_per_s": args.batch_size * args.frames / latency, "sequences_per_s": args.batch_size / latency,
        **cost_and_memory(compiled, latency, args.dtype),
    }
    settings = f"{args.preset}_{args.image_size}_s{args.frames}_b{args.batch_size}_{args.attention}_{args.dtype}"
    name = args.name or f"descriptor_{settings}"
    report(name, [row], list(row))


if __name__ == "__main__":
    main()
