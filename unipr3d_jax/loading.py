"""`load_backbone`: a VGGT backbone and its variables from a PyTorch checkpoint or a converted directory."""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np
from flax import traverse_util

from unipr3d_jax.backbone import VGGTBackbone
from unipr3d_jax.checkpoint_io import open_checkpoint
from unipr3d_jax.config import BackboneConfig
from unipr3d_jax.convert import CONFIG_FILE, PARAMS_DIR, ConversionError, convert_source, target_shapes

# Fields that only change how the model computes, not which weights it has.
_RUNTIME_FIELDS = {"attention_implementation"}


def load_backbone(src: str | os.PathLike, **overrides) -> tuple[VGGTBackbone, dict]:
    """Returns (module, {"params": ...}) for `module.apply`.

    `src` is an upstream VGGT checkpoint (.safetensors, .pt, .pth), converted in memory, or a directory written by
    `python -m unipr3d_jax.convert`. `overrides` are BackboneConfig fields: for a directory only runtime fields
    such as attention_implementation; for a checkpoint also num_heads / dino_num_heads.
    """
    src = Path(src)
    if src.is_dir():
        config, params = _load_converted(src, overrides)
    else:
        with open_checkpoint(src) as source:
            config, params, _ = convert_source(source, **overrides)
    return VGGTBackbone(config), {"params": jax.device_put(params)}


def _load_converted(directory: Path, overrides: dict):
    import orbax.checkpoint as ocp

    config_path = directory / CONFIG_FILE
    if not config_path.is_file() or not (directory / PARAMS_DIR).is_dir():
        raise FileNotFoundError(f"{directory}: not a converted backbone (expected {CONFIG_FILE} and {PARAMS_DIR}/)")
    size_overrides = sorted(set(overrides) - _RUNTIME_FIELDS)
    if size_overrides:
        raise ValueError(f"{directory}: {size_overrides} are fixed by the converted weights; only "
                         f"{sorted(_RUNTIME_FIELDS)} can be overridden")
    config = BackboneConfig.from_dict(json.loads(config_path.read_text()), source=str(config_path)).replace(**overrides)
    expected = target_shapes(config)
    checkpointer = ocp.StandardCheckpointer()
    stored = traverse_util.flatten_dict(checkpointer.metadata(directory.absolute() / PARAMS_DIR).item_metadata.tree)
    stored_shapes = {path: tuple(meta.shape) for path, meta in stored.items()}
    if stored_shapes != expected:
        missing = sorted("/".join(p) for p in set(expected) - set(stored_shapes))
        extra = sorted("/".join(p) for p in set(stored_shapes) - set(expected))
        wrong = sorted(f"{'/'.join(p)}: stored {stored_shapes[p]}, config needs {s}"
                       for p, s in expected.items() if p in stored_shapes and stored_shapes[p] != s)
        raise ConversionError(f"{directory}: stored parameters do not match {CONFIG_FILE}: missing {missing}, "
                              f"unexpected {extra}, shape mismatches {wrong}")
    target = traverse_util.unflatten_dict({p: jax.ShapeDtypeStruct(s, np.float32) for p, s in expected.items()})
    return config, checkpointer.restore(directory.absolute() / PARAMS_DIR, target)
