"""Our DINOv2 encoder (jax.jit, XLA) against the same architecture in PyTorch (timm's *_patch14_reg4_dinov2), on CPU.

    .venv/bin/pip install timm && .venv/bin/python benchmarks/dinov2_vs_timm.py --model small --batch-size 1

Both run random weights in float32 at the same size, image resolution and thread count (torch.set_num_threads to
the cores XLA uses); inference only (timm in eval mode under torch.inference_mode). Median of --repeats calls after
one warm-up; the JAX compile is timed apart. A ratio above 1 means JAX is faster.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).parent))
from common import report, time_compiled

from unipr3d_jax import preset
from unipr3d_jax.cli import image_size
from unipr3d_jax.dinov2 import DinoV2

# timm model name and our DINOv2 sizes (width, depth, heads) of each family member
MODELS = {"small": ("vit_small_patch14_reg4_dinov2", 384, 12, 6),
          "base": ("vit_base_patch14_reg4_dinov2", 768, 12, 12),
          "large": ("vit_large_patch14_reg4_dinov2", 1024, 24, 16)}


def time_timm(name: str, images, repeats: int, threads: int) -> list[float]:
    import timm
    import torch

    torch.set_num_threads(threads)
    model = timm.create_model(name, pretrained=False, dynamic_img_size=True, num_classes=0).eval()
    x = torch.from_numpy(images.transpose(0, 3, 1, 2).copy())
    times = []
    with torch.inference_mode():
        model.forward_features(x)
        for _ in range(repeats):
            start = time.perf_counter()
            model.forward_features(x)
            times.append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", choices=sorted(MODELS), default="small")
    parser.add_argument("--image-size", default="392x518", help="HxW, multiples of 14")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    args = parser.parse_args()
    if jax.default_backend() != "cpu":
        raise SystemExit("this comparison is for CPU; run it with JAX_PLATFORMS=cpu")
    timm_name, width, depth, heads = MODELS[args.model]
    height, image_width = image_size(args.image_size)
    config = preset("tiny", embed_dim=width, dino_depth=depth, dino_num_heads=heads)
    encoder = DinoV2(config)
    images = jax.random.uniform(jax.random.key(0), (args.batch_size, height, image_width, 3), jnp.float32)
    variables = jax.jit(encoder.init)(jax.random.key(1), images)
    _, compile_s, jax_times = time_compiled(lambda v, x: encoder.apply(v, x), (variables, images), args.repeats)
    torch_times = time_timm(timm_name, jax.device_get(images), args.repeats, args.threads)
    jax_s, torch_s = statistics.median(jax_times), statistics.median(torch_times)
    row = {"model": timm_name, "params_M": sum(x.size for x in jax.tree.leaves(variables)) / 1e6,
           "resolution": args.image_size, "batch": args.batch_size, "threads": args.threads,
           "jax_compile_s": compile_s, "jax_ms": jax_s * 1e3, "torch_ms": torch_s * 1e3, "jax_speedup": torch_s / jax_s}
    report(f"dinov2_vs_timm_{args.model}_{args.image_size}_b{args.batch_size}", [row], list(row))


if __name__ == "__main__":
    main()
