"""UniPR-3D in JAX/Flax: VGGT backbone, converters and place-recognition descriptors."""

from unipr3d_jax.backbone import VGGTBackbone, init_backbone
from unipr3d_jax.config import BackboneConfig, HeadConfig, UniPR3DConfig, preset
from unipr3d_jax.model import UniPR3D, init_unipr3d, merge_lora

__all__ = ["BackboneConfig", "HeadConfig", "UniPR3D", "UniPR3DConfig", "VGGTBackbone", "init_backbone",
           "init_unipr3d", "load_backbone", "load_unipr3d", "merge_lora", "preset"]

_LOADERS = ("load_backbone", "load_unipr3d")


def __getattr__(name):
    # Imported lazily so that `python -m unipr3d_jax.convert` does not find the converter already imported.
    if name in _LOADERS:
        from unipr3d_jax import loading

        return getattr(loading, name)
    raise AttributeError(f"module 'unipr3d_jax' has no attribute {name!r}")
