"""UniPR-3D in JAX/Flax: VGGT backbone, converters and place-recognition descriptors."""

from unipr3d_jax.backbone import VGGTBackbone, init_backbone
from unipr3d_jax.config import BackboneConfig, preset
from unipr3d_jax.loading import load_backbone

__all__ = ["BackboneConfig", "VGGTBackbone", "init_backbone", "load_backbone", "preset"]
