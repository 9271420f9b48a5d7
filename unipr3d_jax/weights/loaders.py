"""`load_backbone` and `load_unipr3d`: a model and its variables from a PyTorch checkpoint or a model directory."""

from __future__ import annotations

import os
from pathlib import Path

import jax

from unipr3d_jax.backbone import VGGTBackbone
from unipr3d_jax.config import RUNTIME_FIELDS, BackboneConfig, UniPR3DConfig, platform_compute_dtype
from unipr3d_jax.lora import LORA_COLLECTION
from unipr3d_jax.model import UniPR3D
from unipr3d_jax.weights.checkpoint_files import open_checkpoint
from unipr3d_jax.weights.hub import checkpoint_path
from unipr3d_jax.weights.layer_stacking import stack_layers, unstack_layers
from unipr3d_jax.weights.model_dir import read_model_dir
from unipr3d_jax.weights.torch_mapping import STORED_LORA_CHOICES, convert_source, lora_description



def load_backbone(src: str | os.PathLike, **overrides) -> tuple[VGGTBackbone, dict]:
    """Returns (module, {"params": ...}) for `module.apply`.

    `src` is an upstream VGGT checkpoint (.safetensors, .pt, .pth; `hf://facebook/VGGT-1B` from the Hub, see
    `unipr3d_jax.weights.hub`), converted in memory, or a model directory (written by `python -m
    unipr3d_jax.convert` or a training run). `overrides` are BackboneConfig fields: for a
    directory only runtime fields such as attention_implementation; for a checkpoint also num_heads /
    dino_num_heads. `compute_dtype` defaults to `platform_compute_dtype()` (bfloat16 on accelerators, float32 on
    CPU), whatever the stored config says;
    `scan_layers=True` / `False` gives the scanned or per-block parameter layout, whichever is stored. Weights with
    NaN or infinite values are refused naming the tensors; `allow_non_finite=True` loads them anyway (both loaders).
    """
    config, variables = _load(checkpoint_path(src), BackboneConfig, overrides)
    return VGGTBackbone(config), variables


def load_unipr3d(src: str | os.PathLike, stored_lora: str = "apply", lora_alpha: float | None = None,
                 **overrides) -> tuple[UniPR3D, dict]:
    """Returns (model, variables) with `model.apply(variables, images, frame_mask=None)` -> descriptors.

    `src` is a released UniPR-3D checkpoint (a Lightning `.ckpt`, or a `.pt`/`.safetensors` state dict with the
    reference's keys; `hf://<owner>/<name>/<file>` from the Hub), converted in memory, or a directory written by
    `python -m unipr3d_jax.convert`.

    `stored_lora` decides what stored LoRA adapters mean. The released checkpoints very likely hold base weights
    that already include the merged LoRA update, next to lora_A/lora_B, and the authors' evaluation merges again
    on load. "apply" (default) reproduces that evaluation: stored base plus LoRA, in a separate "lora" collection.
    "ignore" takes the stored base weights alone (the model as it was validated during training). The choice is
    printed. `lora_alpha` is needed only for plain state dicts of models whose alpha is not 2 x rank.
    """
    if stored_lora not in STORED_LORA_CHOICES:
        raise ValueError(f"stored_lora must be one of {STORED_LORA_CHOICES}, got {stored_lora!r}")
    src = checkpoint_path(src)
    if src.is_dir():
        config, variables = _load(src, UniPR3DConfig, overrides)
        if stored_lora == "ignore" and LORA_COLLECTION in variables:
            variables = {k: v for k, v in variables.items() if k != LORA_COLLECTION}
            config = config.replace(lora_rank=0)
    else:
        config, variables = _load(src, UniPR3DConfig, dict(overrides, stored_lora=stored_lora,
                                                           lora_alpha=lora_alpha))
    has_lora = LORA_COLLECTION in variables
    print(f"load_unipr3d({src}): LoRA " + (lora_description(stored_lora) if has_lora or stored_lora == "ignore"
                                            else "none in this checkpoint")
          + f"; computes in {config.backbone.compute_dtype}")
    return UniPR3D(config), variables


def _load(src: Path, kind: type, overrides: dict):
    """(config, variables); compute_dtype and scan_layers (the parameter layout) are applied after reading, so a
    model stored in either layout loads in either."""
    dtype = overrides.pop("compute_dtype", None) or platform_compute_dtype()
    scan = overrides.pop("scan_layers", None)
    allow_non_finite = overrides.pop("allow_non_finite", False)
    if src.is_dir():
        config, variables = _load_converted(src, overrides, allow_non_finite)
    else:
        with open_checkpoint(src) as source:
            config, variables, _ = convert_source(source, allow_non_finite=allow_non_finite, **overrides)
    backbone = config.backbone if isinstance(config, UniPR3DConfig) else config
    if scan is not None and scan != backbone.scan_layers:
        variables = stack_layers(variables, backbone.depth) if scan else unstack_layers(variables)
    config = config.replace(compute_dtype=dtype, scan_layers=backbone.scan_layers if scan is None else scan)
    if not isinstance(config, kind):
        found, loader = ("a UniPR-3D model", "load_unipr3d") if isinstance(config, UniPR3DConfig) else (
            "a VGGT backbone", "load_backbone")
        raise ValueError(f"{src}: holds {found}; load it with {loader}")
    return config, jax.device_put(variables)


def _load_converted(directory: Path, overrides: dict, allow_non_finite: bool):
    size_overrides = sorted(set(overrides) - set(RUNTIME_FIELDS))
    if size_overrides:
        raise ValueError(f"{directory}: {size_overrides} are fixed by the stored weights; only "
                         f"{sorted(RUNTIME_FIELDS)} can be overridden")
    return read_model_dir(directory, overrides, allow_non_finite)
