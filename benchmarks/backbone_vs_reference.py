"""Our VGGT-1B backbone (jax.jit, XLA) against the reference PyTorch aggregator, side by side in one process on CPU;
attention alone at VGGT-1B's shapes (16 heads of 64) against PyTorch's scaled_dot_product_attention; and the other
operations of a block (LayerNorm, the matmuls, GELU, RoPE) by category.

    .venv/bin/pip install loralib   # the reference's vggt.layers imports it
    .venv/bin/python benchmarks/backbone_vs_reference.py --reference REF --frames 1 5
    .venv/bin/python benchmarks/backbone_vs_reference.py --attention-only

REF is a folder holding the reference's `vggt/` package: `git archive HEAD vggt | tar -x -C REF` in a checkout of
github.com/dtc111111/UniPR-3D at commit 9ae5c8130379a01502c31386cd6164209f5f9ed5 (its `vggt/models/aggregator.py`
is VGGT's aggregator). Both backbones run the same weights: the reference aggregator's own initialisation, written to
a temporary `.safetensors` file and loaded with `load_backbone` (random standard-normal tensors, as the conversion
benchmark writes, overflow over 48 blocks). Same 392x518 input, float32, the threads XLA uses; runs alternate
between the two and the median is reported (the JAX compile is timed apart). A ratio above 1 means JAX is faster.
Peak memory: XLA's estimate of the compiled forward's temporaries, and for each framework how far the process's peak
resident memory rises above its size during one call (the peak is reset first; Linux only).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import report

from unipr3d_jax.attention import dot_product_attention

TOKENS_PER_FRAME = 1041  # 37 x 28 patches of a 392x518 image + camera and 4 register tokens
HEADS, HEAD_DIM = 16, 64


def _peak_growth_bytes(call) -> int:
    """How far this process's peak resident memory rises above its current size during `call()`: the peak is
    reset first (Linux: writing 5 to /proc/self/clear_refs)."""
    Path("/proc/self/clear_refs").write_text("5")
    before = _status_bytes("VmRSS")
    call()
    return _status_bytes("VmHWM") - before


def _status_bytes(field: str) -> int:
    line = next(l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith(field + ":"))
    return int(line.split()[1]) * 1024


def _median_alternating(calls: dict, repeats: int) -> dict[str, float]:
    """Median seconds of each zero-argument callable, the callables taking turns `repeats` times."""
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def attention_rows(repeats: int, threads: int, implementations: list[str]) -> list[dict]:
    import torch

    torch.set_num_threads(threads)
    rows = []
    for frames in (1, 5):
        tokens = frames * TOKENS_PER_FRAME
        rng = np.random.default_rng(0)
        q, k, v = (rng.standard_normal((1, tokens, HEADS, HEAD_DIM), dtype=np.float32) for _ in range(3))
        flops = 4 * tokens * tokens * HEADS * HEAD_DIM
        compiled, memory = {}, {}
        for name in implementations:
            fn = jax.jit(lambda a, b, c, name=name: dot_product_attention(a, b, c, implementation=name))
            compiled[name] = fn.lower(q, k, v).compile()
            memory[name] = compiled[name].memory_analysis().temp_size_in_bytes
            np.asarray(compiled[name](q, k, v))
        tq, tk, tv = (torch.from_numpy(x).transpose(1, 2).contiguous() for x in (q, k, v))  # (B, heads, T, D)
        with torch.inference_mode():
            reference = torch.nn.functional.scaled_dot_product_attention(tq, tk, tv).transpose(1, 2).numpy()
            calls = {name: (lambda c=c: c(q, k, v).block_until_ready()) for name, c in compiled.items()}
            calls["torch_sdpa"] = lambda: torch.nn.functional.scaled_dot_product_attention(tq, tk, tv)
            medians = _median_alternating(calls, repeats)
        for name in implementations:
            error = float(np.abs(np.asarray(compiled[name](q, k, v)) - reference).max())
            rows.append({"tokens": tokens, "implementation": name, "ms": medians[name] * 1e3,
                         "gflop_per_s": flops / medians[name] / 1e9, "torch_sdpa_ms": medians["torch_sdpa"] * 1e3,
                         "jax_speedup": medians["torch_sdpa"] / medians[name], "xla_temp_gib": memory[name] / 2**30,
                         "max_abs_vs_torch": error})
    return rows


def op_rows(repeats: int, threads: int) -> list[dict]:
    """The other operations of an aggregator block over the 5,205 tokens of a 5-frame sequence (width 1,024): JAX
    (each jitted alone) against the same PyTorch functions, by category."""
    import flax.linen as nn
    import torch
    import torch.nn.functional as F

    from unipr3d_jax.attention import patch_positions, rope_2d
    from unipr3d_jax.layers import LayerNorm

    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    tokens, width = 5 * TOKENS_PER_FRAME, HEADS * HEAD_DIM
    x = rng.standard_normal((1, tokens, width), dtype=np.float32)
    hidden = rng.standard_normal((1, tokens, 4 * width), dtype=np.float32)
    heads = rng.standard_normal((1, tokens, HEADS, HEAD_DIM), dtype=np.float32)
    w_qkv, w_proj, w_fc1, w_fc2 = (rng.standard_normal(shape, dtype=np.float32) / 32 for shape in (
        (width, 3 * width), (width, width), (width, 4 * width), (4 * width, width)))
    norm = LayerNorm(epsilon=1e-5)
    norm_vars, head_norm_vars = norm.init(jax.random.key(0), x), norm.init(jax.random.key(0), heads)
    positions = np.tile(np.asarray(patch_positions(28, 37, 5)), (5, 1))
    jax_ops = {"layernorm": (lambda a: norm.apply(norm_vars, a), x),
               "q/k layernorm (per head, one of q, k)": (lambda a: norm.apply(head_norm_vars, a), heads),
               "qkv matmul": (lambda a: a @ w_qkv, x), "proj matmul": (lambda a: a @ w_proj, x),
               "fc1 matmul + GELU": (lambda a: nn.gelu(a @ w_fc1, approximate=False), x),
               "fc2 matmul": (lambda a: a @ w_fc2, hidden), "rope (q)": (lambda a: rope_2d(a, positions), heads)}
    t = {name: torch.from_numpy(a) for name, a in (("x", x), ("hidden", hidden))}
    t["heads"] = torch.from_numpy(heads)
    tw = {name: torch.from_numpy(w.T.copy())
          for name, w in (("qkv", w_qkv), ("proj", w_proj), ("fc1", w_fc1), ("fc2", w_fc2))}
    torch_ops = {"layernorm": lambda: F.layer_norm(t["x"], (width,)),
                 "q/k layernorm (per head, one of q, k)": lambda: F.layer_norm(t["heads"], (HEAD_DIM,)),
                 "qkv matmul": lambda: F.linear(t["x"], tw["qkv"]), "proj matmul": lambda: F.linear(t["x"], tw["proj"]),
                 "fc1 matmul + GELU": lambda: F.gelu(F.linear(t["x"], tw["fc1"])),
                 "fc2 matmul": lambda: F.linear(t["hidden"], tw["fc2"]),
                 "rope (q)": None}  # the reference's RoPE is its own module: timed with the backbone only
    rows = []
    with torch.inference_mode():
        for name, (fn, arg) in jax_ops.items():
            compiled = jax.jit(fn).lower(arg).compile()
            compiled(arg).block_until_ready()
            calls = {"jax": lambda: compiled(arg).block_until_ready()}
            if torch_ops[name] is not None:
                calls["torch"] = torch_ops[name]
            medians = _median_alternating(calls, repeats)
            rows.append({"op": name, "tokens": tokens, "jax_ms": medians["jax"] * 1e3,
                         "torch_ms": medians["torch"] * 1e3 if "torch" in medians else None,
                         "jax_speedup": medians["torch"] / medians["jax"] if "torch" in medians else None})
    return rows


def backbone_rows(reference: Path, frame_counts: list[int], repeats: int, threads: int,
                  implementation: str | None) -> list[dict]:
    import torch
    from safetensors.torch import save_file

    from unipr3d_jax.weights import load_backbone

    sys.path.insert(0, str(reference))
    from vggt.models.aggregator import Aggregator

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    aggregator = Aggregator(img_size=518, patch_size=14, embed_dim=1024).eval()
    with tempfile.TemporaryDirectory() as tmp:
        weights = Path(tmp) / "aggregator.safetensors"
        save_file({f"aggregator.{k}": v.contiguous() for k, v in aggregator.state_dict().items()}, str(weights))
        runtime = {} if implementation is None else {"attention_implementation": implementation}
        model, variables = load_backbone(weights, compute_dtype="float32", num_heads=HEADS, dino_num_heads=HEADS,
                                         **runtime)
    forward = jax.jit(lambda v, x: model.apply(v, x)["layers"][-1])
    rows = []
    for frames in frame_counts:
        images = np.random.default_rng(frames).uniform(size=(1, frames, 392, 518, 3)).astype(np.float32)
        torch_images = torch.from_numpy(images.transpose(0, 1, 4, 2, 3).copy())
        start = time.perf_counter()
        compiled = forward.lower(variables, images).compile()
        compile_s = time.perf_counter() - start
        ours = np.asarray(compiled(variables, images))
        jax_peak = _peak_growth_bytes(lambda: compiled(variables, images).block_until_ready())
        with torch.inference_mode():
            theirs = aggregator(torch_images)[0][-1].numpy()
            torch_peak = _peak_growth_bytes(lambda: aggregator(torch_images))
            medians = _median_alternating({"jax": lambda: compiled(variables, images).block_until_ready(),
                                           "torch": lambda: aggregator(torch_images)}, repeats)
        memory = compiled.memory_analysis()
        rows.append({"frames": frames, "attention": implementation or "default", "jax_compile_s": compile_s,
                     "jax_s": medians["jax"], "torch_s": medians["torch"], "jax_speedup": medians["torch"] / medians["jax"],
                     "jax_xla_temp_gib": memory.temp_size_in_bytes / 2**30, "jax_peak_growth_gib": jax_peak / 2**30,
                     "torch_peak_growth_gib": torch_peak / 2**30,
                     "max_abs_diff": float(np.abs(ours - theirs).max()), "max_abs_output": float(np.abs(theirs).max())})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reference", type=Path, help="folder holding the reference's vggt/ package")
    parser.add_argument("--frames", type=int, nargs="+", default=[1, 5])
    parser.add_argument("--attention", default="", help="attention_implementation of the JAX backbone ('' default)")
    parser.add_argument("--attention-only", action="store_true", help="only attention and the other block operations")
    parser.add_argument("--implementations", nargs="+", default=["xla", "blockwise"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    args = parser.parse_args()
    if jax.default_backend() != "cpu":
        raise SystemExit("this comparison is for CPU; run it with JAX_PLATFORMS=cpu")
    rows = attention_rows(args.repeats * 3, args.threads, args.implementations)
    report("attention_vs_torch", rows, list(rows[0]))
    rows = op_rows(args.repeats * 3, args.threads)
    report("block_ops_vs_torch", rows, list(rows[0]))
    if args.attention_only:
        return
    if args.reference is None or not (args.reference / "vggt" / "models" / "aggregator.py").is_file():
        raise SystemExit("--reference must name a folder holding the reference's vggt/ package (see --help)")
    rows = backbone_rows(args.reference, args.frames, args.repeats, args.threads, args.attention or None)
    report(f"backbone_vs_reference_{args.attention or 'default'}", rows, list(rows[0]))


if __name__ == "__main__":
    main()
