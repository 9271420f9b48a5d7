"""UniPR-3D in JAX/Flax: VGGT backbone, converters and place-recognition descriptors."""

from unipr3d_jax.backbone import VGGTBackbone, init_backbone
from unipr3d_jax.config import BackboneConfig, preset

__all__ = ["BackboneConfig", "VGGTBackbone", "init_backbone", "load_backbone", "preset"]


def __getattr__(name):
    # Imported lazily so that `python -m unipr3d_jax.convert` does not find the converter already imported.
    if name == "load_backbone":
        from unipr3d_jax.loading import load_backbone

        return load_backbone
    raise AttributeError(f"module 'unipr3d_jax' has no attribute {name!r}")
