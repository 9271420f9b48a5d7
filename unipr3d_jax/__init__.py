"""UniPR-3D in JAX/Flax: VGGT backbone, converters and place-recognition descriptors."""

import importlib

from unipr3d_jax.platforms import cpu_where_no_accelerator

cpu_where_no_accelerator()  # before anything asks JAX for devices: quiet plugins on a machine without their hardware

# Each public name and the module it lives in, imported on first use: a process that needs one part of the package
# (the input pipeline's worker processes) does not import Flax and the model.
_HOMES = {
    "BackboneConfig": "unipr3d_jax.config", "HeadConfig": "unipr3d_jax.config",
    "UniPR3DConfig": "unipr3d_jax.config", "preset": "unipr3d_jax.config", "tiny_unipr3d": "unipr3d_jax.config",
    "VGGTBackbone": "unipr3d_jax.backbone", "init_backbone": "unipr3d_jax.backbone",
    "UniPR3D": "unipr3d_jax.model", "init_unipr3d": "unipr3d_jax.model", "merge_lora": "unipr3d_jax.model",
    "load_backbone": "unipr3d_jax.weights", "load_unipr3d": "unipr3d_jax.weights",
}
__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module 'unipr3d_jax' has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOMES[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
