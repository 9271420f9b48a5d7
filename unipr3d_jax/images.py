"""The images the backbone accepts, (B, S, H, W, 3) RGB: uint8 0-255 (what the input pipelines give: a quarter of
the bytes on the host and on the way to the devices) or float32 in [0, 1]; and their checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


IMAGE_DTYPES = (np.dtype(np.uint8), np.dtype(np.float32))


def to_unit_interval(images):
    """uint8 images as float32 in [0, 1], the very values `data.decode.to_unit_float` divides to on the host;
    float32 as they are."""
    if images.dtype != jnp.uint8:
        return images
    # XLA turns a division by a constant, or by any broadcast value, into a multiplication by its reciprocal, which
    # rounds 126 of the 256 levels to another float32: the divisor is a whole array it cannot see through. (A
    # 256-entry table gathered by level is exact too, but is a gather on TPU, where libtpu cannot estimate it.)
    levels = jnp.full(images.shape, 255, jnp.float32)
    return images.astype(jnp.float32) / jax.lax.optimization_barrier(levels)


def check_image_batch(images, patch_size: int, name: str = "images") -> None:
    """Shape and dtype checks that hold at trace time (no values are read)."""
    shape, dtype = tuple(images.shape), np.dtype(images.dtype)
    if len(shape) != 5 or shape[-1] != 3:
        raise ValueError(f"{name} must be (batch, frames, height, width, 3) RGB, got shape {shape}")
    if dtype not in IMAGE_DTYPES:
        raise ValueError(f"{name} must be uint8 (0-255) or float32 in [0, 1], got dtype {dtype}")
    height, width = shape[2:4]
    if height < patch_size or width < patch_size or height % patch_size or width % patch_size:
        raise ValueError(f"{name} height and width must be positive multiples of the patch size {patch_size}, "
                         f"got {height}x{width}")


def check_image_range(images, name: str = "images") -> None:
    """Host-side value check: catches 0-255 images passed where [0, 1] is expected."""
    images = np.asarray(images)
    if images.size and not np.isfinite(images).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    if images.size and (images.min() < 0.0 or images.max() > 1.0):
        raise ValueError(f"{name} values must lie in [0, 1], found [{images.min():.4g}, {images.max():.4g}]; "
                         "divide 8-bit images by 255")
