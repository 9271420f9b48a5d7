"""Weights on disk: foreign checkpoints read as data (`checkpoint_files`), the PyTorch-to-Flax mapping
(`torch_mapping`), the two parameter layouts (`layer_stacking`), the project's model directory (`model_dir`) and
the public loaders (`loaders`)."""

from unipr3d_jax.weights.loaders import load_backbone, load_unipr3d

__all__ = ["load_backbone", "load_unipr3d"]
