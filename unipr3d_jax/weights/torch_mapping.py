"""The PyTorch-to-Flax mapping: model sizes inferred from tensor shapes, each Flax leaf paired with its PyTorch key
and layout, and a checkpoint's tensors moved into Flax variables.

Strict both ways: every source tensor is mapped or on the list of intentionally dropped tensors, every Flax leaf is
filled exactly once, and every shape must match. UniPR-3D checkpoints (plain state dicts, or Lightning `.ckpt` files
whose keys carry a "model." prefix) are recognised by their descriptor heads.
"""

from __future__ import annotations

import collections
import math
import os
import re

import jax
import numpy as np
from flax import traverse_util

from unipr3d_jax.config import BackboneConfig, HeadConfig, UniPR3DConfig, model_config_to_dict
from unipr3d_jax.model import variable_shapes
from unipr3d_jax.weights.checkpoint_files import TensorSource
from unipr3d_jax.weights.finite import check_finite, non_finite_count

SOURCE_PREFIX = "aggregator."
LIGHTNING_PREFIX = "model."
HEAD_PREFIXES = ("geo_salad_head.", "dino_salad_head.")
STORED_LORA_CHOICES = ("apply", "ignore")
# Parts of the VGGT checkpoint that place recognition does not use, dropped on purpose and listed in the report.
DROPPED_PREFIXES = {
    "camera_head.": "camera-pose head",
    "depth_head.": "depth head",
    "point_head.": "point-map head",
    "track_head.": "tracking head",
}
DROPPED_KEYS = {"aggregator.patch_embed.mask_token": "masked-token training only; unused at inference"}
_NUMBERED = re.compile(r"^(blocks|frame_blocks|global_blocks)_(\d+)$")
_POINTWISE_CONVS = ("patch_cluster_features", "patch_score")  # 1x1 convs in PyTorch, Dense layers here


class ConversionError(ValueError):
    """The source does not correspond one-to-one to the Flax tree."""


def torch_key(variable_path: tuple[str, ...], root: str = "") -> str:
    """('params', 'frame_blocks_3', 'attn', 'qkv', 'kernel') -> root + 'frame_blocks.3.attn.qkv.weight'.

    The first element is the variable collection ("params" or "lora"), which PyTorch keys do not name.
    """
    parts = [_NUMBERED.sub(r"\1.\2", p) for p in variable_path[1:-1]]
    leaf = variable_path[-1]
    parts.append("weight" if leaf in ("kernel", "scale") else leaf)
    return root + ".".join(parts)


def _is_pointwise_conv(variable_path) -> bool:
    return len(variable_path) >= 3 and variable_path[-3] in _POINTWISE_CONVS


def to_flax_layout(variable_path: tuple[str, ...], array: np.ndarray) -> np.ndarray:
    """Linear (out, in) and 1x1 conv (out, in, 1, 1) -> (in, out); conv OIHW -> HWIO; LoRA A (r, in) -> (in, r)
    and B (out, r) -> (r, out); everything else unchanged."""
    leaf = variable_path[-1]
    if leaf == "kernel" and _is_pointwise_conv(variable_path):
        return np.ascontiguousarray(array.reshape(array.shape[:2]).T)
    if leaf in ("kernel", "lora_A", "lora_B") and array.ndim == 2:
        return np.ascontiguousarray(array.T)
    if leaf == "kernel" and array.ndim == 4:
        return np.ascontiguousarray(array.transpose(2, 3, 1, 0))
    return array


def source_shape(variable_path: tuple[str, ...], flax_shape: tuple[int, ...]) -> tuple[int, ...]:
    """The PyTorch shape that maps onto a Flax leaf of this shape."""
    leaf = variable_path[-1]
    if leaf == "kernel" and _is_pointwise_conv(variable_path):
        return tuple(flax_shape[::-1]) + (1, 1)
    if leaf in ("kernel", "lora_A", "lora_B") and len(flax_shape) == 2:
        return tuple(flax_shape[::-1])
    if leaf == "kernel" and len(flax_shape) == 4:
        h, w, i, o = flax_shape
        return (o, i, h, w)
    return tuple(flax_shape)


def dropped_reason(key: str, extra: dict[str, str] | None = None) -> str | None:
    if extra and key in extra:
        return extra[key]
    if key in DROPPED_KEYS:
        return DROPPED_KEYS[key]
    return next((why for prefix, why in DROPPED_PREFIXES.items() if key.startswith(prefix)), None)


def is_unipr3d(shapes) -> bool:
    return any(k.startswith(HEAD_PREFIXES) for k in shapes)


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


def infer_unipr3d_config(shapes: dict[str, tuple[int, ...]], hyper_parameters: dict | None = None,
                         stored_lora: str = "apply", lora_alpha: float | None = None,
                         **backbone_overrides) -> tuple[UniPR3DConfig, list[str]]:
    """Backbone and head sizes from the shapes; the LoRA rank from lora_A, its alpha from the Lightning
    hyper-parameters, `lora_alpha`, or else the released models' alpha = 2 * rank."""
    if stored_lora not in STORED_LORA_CHOICES:
        raise ValueError(f"stored_lora must be one of {STORED_LORA_CHOICES}, got {stored_lora!r}")
    backbone, notes = infer_config(shapes, **backbone_overrides)
    ranks = {shape[0] for key, shape in shapes.items() if key.endswith(".lora_A")}
    if len(ranks) > 1:
        raise ConversionError(f"LoRA adapters of different ranks {sorted(ranks)}; one rank is supported")
    rank = ranks.pop() if ranks and stored_lora == "apply" else 0
    if rank:
        stored_alpha = (hyper_parameters or {}).get("lora_alpha")
        if lora_alpha is None and stored_alpha is None:
            lora_alpha = 2.0 * rank
            notes.append(f"lora_alpha={lora_alpha:g}: not stored in a plain state dict; assumed the released "
                         "scaling alpha / rank = 2; override with --lora-alpha")
        elif lora_alpha is None:
            lora_alpha = float(stored_alpha)
            notes.append(f"lora_alpha={lora_alpha:g}: from the checkpoint's hyper_parameters")
        backbone = backbone.replace(lora_rank=rank, lora_alpha=float(lora_alpha))
    heads = HeadConfig(**_head_sizes(shapes, "geo_salad_head."))
    if _head_sizes(shapes, "dino_salad_head.") != _head_sizes(shapes, "geo_salad_head."):
        raise ConversionError("the geo and dino heads have different sizes; both must share one HeadConfig")
    notes.append(f"heads: dropout {heads.dropout} and {heads.sinkhorn_iters} Sinkhorn iterations are not stored; "
                 "the released values")
    return UniPR3DConfig(backbone, heads), notes


def _head_sizes(shapes, prefix: str) -> dict[str, int]:
    def out_width(key: str) -> int:
        if prefix + key not in shapes:
            raise ConversionError(f"cannot infer the head sizes: source tensor {prefix + key!r} is missing")
        return shapes[prefix + key][0]

    pooling = "register_token_pooling."
    return dict(num_clusters=out_width("patch_score.3.weight"), cluster_dim=out_width("patch_cluster_features.3.weight"),
                hidden_dim=out_width("patch_score.0.weight"), token_hidden_dim=out_width(pooling + "pre_proj.0.weight"),
                token_mid_dim=out_width(pooling + "pre_proj.3.weight"),
                token_post_hidden_dim=out_width(pooling + "post_proj.0.weight"),
                token_dim=out_width(pooling + "post_proj.3.weight"))


def plan_conversion(shapes: dict[str, tuple[int, ...]], config: BackboneConfig | UniPR3DConfig,
                    extra_dropped: dict[str, str] | None = None):
    """Pairs each Flax leaf with its source key; raises listing every unmapped, missing or misshapen tensor."""
    targets = variable_shapes(config)
    root = "" if isinstance(config, UniPR3DConfig) else SOURCE_PREFIX
    plan = {path: torch_key(path, root) for path in targets}
    problems = []
    claimed = collections.Counter(plan.values())
    problems += [f"source key {k!r} would fill {n} Flax leaves" for k, n in claimed.items() if n > 1]
    missing = sorted(k for k in plan.values() if k not in shapes)
    if missing:
        problems.append(f"missing from the checkpoint ({len(missing)}): {missing}")
    for path, key in plan.items():
        expected = source_shape(path, targets[path])
        if key in shapes and tuple(shapes[key]) != expected:
            problems.append(f"shape mismatch for {key!r}: checkpoint has {tuple(shapes[key])}, "
                            f"the model needs {expected} (Flax leaf {'/'.join(path)} {targets[path]})")
    mapped = set(plan.values())
    unexpected = sorted(k for k in shapes if k not in mapped and dropped_reason(k, extra_dropped) is None)
    if unexpected:
        problems.append(f"unexpected tensors in the checkpoint ({len(unexpected)}), neither mapped nor on the "
                        f"dropped list: {unexpected}")
    if problems:
        kind = "UniPR-3D model" if isinstance(config, UniPR3DConfig) else "VGGT backbone"
        raise ConversionError(f"checkpoint does not match the {kind}:\n  " + "\n  ".join(problems))
    dropped = sorted(k for k in shapes if k not in mapped)
    return plan, dropped


def convert_source(source: TensorSource, stored_lora: str = "apply", lora_alpha: float | None = None,
                   allow_non_finite: bool = False, **overrides):
    """Returns (config, variables as a nested dict of host-resident jax arrays, report).

    For UniPR-3D checkpoints `stored_lora` says what to do with stored LoRA adapters: "apply" them on top of the
    stored base weights (what the reference evaluation computes; the released checkpoints most likely hold base
    weights with the update already merged, so this counts it twice, as the published numbers do) or "ignore"
    them (the stored base weights alone, the model as validated during training). Each tensor is read, transposed
    and moved into a jax array before the next one is read; jax arrays (unlike numpy ones) are written by Orbax
    without an extra full copy, so peak memory stays near 1.5x the checkpoint. Tensors with NaN or infinite values
    are refused naming them, unless `allow_non_finite`.
    """
    notes = []
    if source.strip_common_prefix(LIGHTNING_PREFIX):
        notes.append(f"keys carried the Lightning prefix {LIGHTNING_PREFIX!r}; stripped")
    extra_dropped = {}
    if is_unipr3d(source.shapes):
        config, more = infer_unipr3d_config(source.shapes, source.metadata.get("hyper_parameters"), stored_lora,
                                            lora_alpha, **overrides)
        if stored_lora == "ignore":
            extra_dropped = {k: "stored LoRA adapters, not applied (stored_lora='ignore')" for k in source.shapes
                             if k.endswith((".lora_A", ".lora_B"))}
        has_lora = any(k.endswith(".lora_A") for k in source.shapes)
        notes.append(f"LoRA: {lora_description(stored_lora) if has_lora else 'none stored'}")
    else:
        config, more = infer_config(source.shapes, **overrides)
    notes += more
    plan, dropped = plan_conversion(source.shapes, config, extra_dropped)
    host = jax.devices("cpu")[0]
    flat, non_finite = {}, {}
    for path, key in plan.items():
        array = to_flax_layout(path, source.get(key))
        non_finite[key] = non_finite_count(array)
        flat[path] = jax.device_put(array, host)
    check_finite(non_finite, str(source.path), allow_non_finite)
    variables = traverse_util.unflatten_dict(flat)
    by_reason = collections.defaultdict(list)
    for key in dropped:
        by_reason[dropped_reason(key, extra_dropped)].append(key)
    report = {
        "source": os.fspath(source.path),
        "format": source.format,
        "model": "unipr3d" if isinstance(config, UniPR3DConfig) else "vggt",
        "source_tensors": len(source.shapes),
        "mapped_tensors": len(plan),
        "mapped_parameters": int(sum(a.size for a in flat.values())),
        "dropped_tensors": len(dropped),
        "dropped": {reason: {"count": len(keys), "parameters": int(sum(math.prod(source.shapes[k]) for k in keys)),
                             "keys": keys} for reason, keys in sorted(by_reason.items())},
        "source_dtypes": dict(collections.Counter(source.dtypes.values())),
        "config": model_config_to_dict(config),
        "notes": notes,
    }
    return config, variables, report


def lora_description(stored_lora: str) -> str:
    if stored_lora == "apply":
        return ("applied on top of the stored base weights (stored_lora='apply'), as the reference evaluation "
                "does; use stored_lora='ignore' for the stored base weights alone")
    return "ignored (stored_lora='ignore'): the stored base weights alone"
