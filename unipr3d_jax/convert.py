"""Convert an upstream PyTorch VGGT checkpoint into a Flax parameter tree and an Orbax checkpoint.

    python -m unipr3d_jax.convert model.safetensors converted/vggt_1b

Strict both ways: every source tensor is mapped or on the list of intentionally dropped tensors, every Flax leaf is
filled exactly once, and every shape must match. The output directory holds `params/` (Orbax), `config.json` and
`conversion_report.json`, and appears atomically.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import os
import re
import shutil
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from unipr3d_jax.backbone import VGGTBackbone
from unipr3d_jax.checkpoint_io import CheckpointError, TensorSource, open_checkpoint
from unipr3d_jax.config import BackboneConfig

SOURCE_PREFIX = "aggregator."
# Parts of the VGGT checkpoint that place recognition does not use, dropped on purpose and listed in the report.
DROPPED_PREFIXES = {
    "camera_head.": "camera-pose head",
    "depth_head.": "depth head",
    "point_head.": "point-map head",
    "track_head.": "tracking head",
}
DROPPED_KEYS = {"aggregator.patch_embed.mask_token": "masked-token training only; unused at inference"}
_NUMBERED = re.compile(r"^(blocks|frame_blocks|global_blocks)_(\d+)$")
PARAMS_DIR, CONFIG_FILE, REPORT_FILE = "params", "config.json", "conversion_report.json"


class ConversionError(ValueError):
    """The source does not correspond one-to-one to the Flax tree."""


def torch_key(flax_path: tuple[str, ...]) -> str:
    """('frame_blocks_3', 'attn', 'qkv', 'kernel') -> 'aggregator.frame_blocks.3.attn.qkv.weight'."""
    parts = [_NUMBERED.sub(r"\1.\2", p) for p in flax_path[:-1]]
    leaf = flax_path[-1]
    parts.append("weight" if leaf in ("kernel", "scale") else leaf)
    return SOURCE_PREFIX + ".".join(parts)


def to_flax_layout(leaf_name: str, array: np.ndarray) -> np.ndarray:
    """Linear (out, in) -> (in, out); conv OIHW -> HWIO; everything else unchanged."""
    if leaf_name == "kernel" and array.ndim == 2:
        return np.ascontiguousarray(array.T)
    if leaf_name == "kernel" and array.ndim == 4:
        return np.ascontiguousarray(array.transpose(2, 3, 1, 0))
    return array


def source_shape(leaf_name: str, flax_shape: tuple[int, ...]) -> tuple[int, ...]:
    """The PyTorch shape that maps onto a Flax leaf of this shape."""
    if leaf_name == "kernel" and len(flax_shape) == 2:
        return flax_shape[::-1]
    if leaf_name == "kernel" and len(flax_shape) == 4:
        h, w, i, o = flax_shape
        return (o, i, h, w)
    return tuple(flax_shape)


def dropped_reason(key: str) -> str | None:
    if key in DROPPED_KEYS:
        return DROPPED_KEYS[key]
    return next((why for prefix, why in DROPPED_PREFIXES.items() if key.startswith(prefix)), None)


def infer_config(shapes: dict[str, tuple[int, ...]], num_heads: int | None = None,
                 dino_num_heads: int | None = None, **overrides) -> tuple[BackboneConfig, list[str]]:
    """Sizes from tensor shapes; `num_heads` is checked against them, `dino_num_heads` is not determined by them."""

    def shape(key: str) -> tuple[int, ...]:
        if SOURCE_PREFIX + key not in shapes:
            raise ConversionError(f"cannot infer the model size: source tensor {SOURCE_PREFIX + key!r} is missing")
        return shapes[SOURCE_PREFIX + key]

    def count(group: str) -> int:
        pattern = re.compile(re.escape(SOURCE_PREFIX + group) + r"\.(\d+)\.")
        return len({m.group(1) for k in shapes if (m := pattern.match(k))})

    notes = []
    embed_dim = shape("camera_token")[-1]
    head_dim = shape("frame_blocks.0.attn.q_norm.weight")[0]
    inferred_heads = embed_dim // head_dim
    if num_heads is not None and num_heads != inferred_heads:
        raise ConversionError(f"num_heads={num_heads} contradicts the checkpoint: q_norm has head_dim {head_dim}, "
                              f"so {embed_dim} channels make {inferred_heads} heads")
    if dino_num_heads is None:
        dino_num_heads = inferred_heads
        notes.append(f"dino_num_heads={dino_num_heads}: not determined by the shapes, assumed equal to the "
                     f"aggregator's head count (VGGT-1B uses 16 for both); override with --dino-num-heads")
    mlp_dim = shape("frame_blocks.0.mlp.fc1.weight")[0]
    dino_mlp_dim = shape("patch_embed.blocks.0.mlp.fc1.weight")[0]
    if mlp_dim != dino_mlp_dim:
        raise ConversionError(f"the aggregator MLP width {mlp_dim} differs from DINOv2's {dino_mlp_dim}; "
                              "one mlp_ratio is supported")
    pos_tokens = shape("patch_embed.pos_embed")[1] - 1
    grid = math.isqrt(pos_tokens)
    if grid * grid != pos_tokens:
        raise ConversionError(f"patch_embed.pos_embed has {pos_tokens} patch positions, not a square grid")
    values = dict(
        embed_dim=embed_dim, depth=count("frame_blocks"), num_heads=inferred_heads, dino_depth=count(
            "patch_embed.blocks"), dino_num_heads=dino_num_heads, mlp_ratio=mlp_dim / embed_dim,
        num_register_tokens=shape("register_token")[2], patch_size=shape("patch_embed.patch_embed.proj.weight")[-1],
        pos_embed_grid=grid)
    if count("global_blocks") != values["depth"]:
        raise ConversionError(f"{values['depth']} frame blocks but {count('global_blocks')} global blocks")
    if "rope_frequency" not in overrides:
        notes.append("rope_frequency=100: not stored in the checkpoint; VGGT's value")
    return BackboneConfig(**values).replace(**overrides), notes


def target_shapes(config: BackboneConfig) -> dict[tuple[str, ...], tuple[int, ...]]:
    """Every Flax parameter leaf of this config with its shape, without allocating anything."""
    model = VGGTBackbone(config)
    p = config.patch_size
    images = jax.ShapeDtypeStruct((1, 2, p, p, 3), jnp.float32)
    abstract = jax.eval_shape(model.init, jax.random.key(0), images)["params"]
    return {path: tuple(leaf.shape) for path, leaf in traverse_util.flatten_dict(abstract).items()}


def plan_conversion(shapes: dict[str, tuple[int, ...]], config: BackboneConfig):
    """Pairs each Flax leaf with its source key; raises listing every unmapped, missing or misshapen tensor."""
    targets = target_shapes(config)
    plan = {path: torch_key(path) for path in targets}
    problems = []
    claimed = collections.Counter(plan.values())
    problems += [f"source key {k!r} would fill {n} Flax leaves" for k, n in claimed.items() if n > 1]
    missing = sorted(k for k in plan.values() if k not in shapes)
    if missing:
        problems.append(f"missing from the checkpoint ({len(missing)}): {missing}")
    for path, key in plan.items():
        expected = source_shape(path[-1], targets[path])
        if key in shapes and tuple(shapes[key]) != expected:
            problems.append(f"shape mismatch for {key!r}: checkpoint has {tuple(shapes[key])}, "
                            f"the model needs {expected} (Flax leaf {'/'.join(path)} {targets[path]})")
    mapped = set(plan.values())
    unexpected = sorted(k for k in shapes if k not in mapped and dropped_reason(k) is None)
    if unexpected:
        problems.append(f"unexpected tensors in the checkpoint ({len(unexpected)}), neither mapped nor on the "
                        f"dropped list: {unexpected}")
    if problems:
        raise ConversionError("checkpoint does not match the VGGT backbone:\n  " + "\n  ".join(problems))
    dropped = sorted(k for k in shapes if k not in mapped)
    return plan, dropped


def convert_source(source: TensorSource, **overrides):
    """Returns (config, params as a nested dict of host-resident jax arrays, report).

    Each tensor is read, transposed and moved into a jax array before the next one is read; jax arrays (unlike
    numpy ones) are written by Orbax without an extra full copy, so peak memory stays near 1.5x the checkpoint.
    """
    config, notes = infer_config(source.shapes, **overrides)
    plan, dropped = plan_conversion(source.shapes, config)
    host = jax.devices("cpu")[0]
    flat = {}
    for path, key in plan.items():
        flat[path] = jax.device_put(to_flax_layout(path[-1], source.get(key)), host)
    params = traverse_util.unflatten_dict(flat)
    by_reason = collections.defaultdict(list)
    for key in dropped:
        by_reason[dropped_reason(key)].append(key)
    report = {
        "source": os.fspath(source.path),
        "format": source.format,
        "source_tensors": len(source.shapes),
        "mapped_tensors": len(plan),
        "mapped_parameters": int(sum(a.size for a in flat.values())),
        "dropped_tensors": len(dropped),
        "dropped": {reason: {"count": len(keys), "parameters": int(sum(math.prod(source.shapes[k]) for k in keys)),
                             "keys": keys} for reason, keys in sorted(by_reason.items())},
        "source_dtypes": dict(collections.Counter(source.dtypes.values())),
        "config": dataclasses.asdict(config),
        "notes": notes,
    }
    return config, params, report


def check_output_free(dst: str | os.PathLike) -> Path:
    dst = Path(dst).absolute()
    if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
        raise FileExistsError(f"{dst}: already exists; choose a new output directory or remove it")
    return dst


def write_converted(dst: str | os.PathLike, config: BackboneConfig, params, report) -> Path:
    """Writes params (Orbax), config and report into a temporary sibling, then renames it to dst."""
    import orbax.checkpoint as ocp

    dst = check_output_free(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    staging = dst.parent / f".{dst.name}.partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        checkpointer = ocp.StandardCheckpointer()
        checkpointer.save(staging / PARAMS_DIR, params)
        checkpointer.wait_until_finished()
        (staging / CONFIG_FILE).write_text(config.to_json() + "\n")
        (staging / REPORT_FILE).write_text(json.dumps(report, indent=2) + "\n")
        if dst.exists():
            dst.rmdir()
        os.replace(staging, dst)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return dst


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m unipr3d_jax.convert", description=__doc__.split("\n")[0])
    parser.add_argument("src", help="VGGT checkpoint: .safetensors, or a .pt/.pth state dict (needs torch)")
    parser.add_argument("dst", help="output directory (must not exist yet)")
    parser.add_argument("--num-heads", type=int, help="aggregator heads (checked against the q_norm shape)")
    parser.add_argument("--dino-num-heads", type=int, help="DINOv2 heads (not determined by shapes; "
                                                           "default: the aggregator's)")
    args = parser.parse_args(argv)
    try:
        check_output_free(args.dst)  # before the minutes a full-size conversion takes
        with open_checkpoint(args.src) as source:
            config, params, report = convert_source(source, num_heads=args.num_heads,
                                                    dino_num_heads=args.dino_num_heads)
        dst = write_converted(args.dst, config, params, report)
    except (CheckpointError, ConversionError, FileExistsError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    for note in report["notes"]:
        print(f"note: {note}")
    print(f"converted {report['mapped_tensors']} tensors ({report['mapped_parameters']:,} parameters), dropped "
          f"{report['dropped_tensors']} ({', '.join(report['dropped']) or 'none'}) -> {dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
