"""UniPR-3D in JAX/Flax: VGGT backbone, converters and place-recognition descriptors."""

from unipr3d_jax.backbone import VGGTBackbone, init_backbone
from unipr3d_jax.config import BackboneConfig, HeadConfig, UniPR3DConfig, preset, tiny_unipr3d
from unipr3d_jax.model import UniPR3D, init_unipr3d, merge_lora
from unipr3d_jax.weights import load_backbone, load_unipr3d

__all__ = ["BackboneConfig", "HeadConfig", "UniPR3D", "UniPR3DConfig", "VGGTBackbone", "init_backbone",
           "init_unipr3d", "load_backbone", "load_unipr3d", "merge_lora", "preset", "tiny_unipr3d"]
