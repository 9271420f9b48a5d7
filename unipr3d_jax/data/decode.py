"""Image files to float32 RGB in [0, 1] at the model's size, resampled as the reference's Pillow pipeline does.

The reference resizes PIL images with `BILINEAR`, which for downscaling is an antialiased triangle filter applied
horizontally then vertically, rounding to 8 bits after each pass. `resize_like_pil` does the same with sparse
fixed-point weight matrices, like Pillow's integer arithmetic: on the real photographs we have it reproduces Pillow
13 bit for bit at the protocols' sizes, where OpenCV's INTER_AREA is off by up to 21 levels and INTER_LINEAR by up
to 54 (benchmarks/README.md). For some strongly anisotropic resizes (one axis shrunk much more than the other)
Pillow runs the vertical pass first, and the two then differ by at most one level.
"""

from __future__ import annotations

import functools
import io
import os
from pathlib import Path

import imagesize
import numpy as np

from unipr3d_jax.data.records import DatasetError

_JPEG_START, _JPEG_END = b"\xff\xd8", b"\xff\xd9"
# Pillow's decompression-bomb limit: a small file can declare a huge image; refused before it is decoded.
DEFAULT_MAX_IMAGE_PIXELS = 89_478_485
MAX_PIXELS_VARIABLE = "UNIPR3D_MAX_IMAGE_PIXELS"
_PRECISION_BITS = 22  # Pillow's fixed-point precision for 8-bit resampling (32 - 8 - 2)
_ONE = 1 << _PRECISION_BITS


def read_rgb(path: str | os.PathLike, min_side: int = 1) -> np.ndarray:
    """uint8 (H, W, 3) RGB from any image OpenCV decodes (grayscale, RGBA and palette files become RGB; alpha is
    dropped as Pillow's convert("RGB") does). EXIF orientation is ignored, as Pillow ignores it."""
    import cv2

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise DatasetError(f"{path}: cannot read ({error.strerror})") from error
    if not data:
        raise DatasetError(f"{path}: empty file (0 bytes)")
    _check_declared_size(path, data)
    if data.startswith(_JPEG_START) and _JPEG_END not in data[-64:]:
        raise DatasetError(f"{path}: truncated JPEG (no end-of-image marker)")
    try:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    except cv2.error as error:  # OpenCV raises for some malformed headers instead of returning None
        raise DatasetError(f"{path}: not a decodable image ({str(error).strip().splitlines()[-1]})") from error
    if bgr is None:
        raise DatasetError(f"{path}: not a decodable image")
    if min(bgr.shape[:2]) < min_side:
        raise DatasetError(f"{path}: image is {bgr.shape[1]}x{bgr.shape[0]}, smaller than {min_side} pixels")
    return np.ascontiguousarray(bgr[..., ::-1])


def _check_declared_size(path: Path, data: bytes) -> None:
    """Refuses an image whose header declares more pixels than the limit ($UNIPR3D_MAX_IMAGE_PIXELS, default
    Pillow's), before decoding allocates them."""
    limit = int(os.environ.get(MAX_PIXELS_VARIABLE, DEFAULT_MAX_IMAGE_PIXELS))
    width, height = imagesize.get(io.BytesIO(data))  # (-1, -1) when the header is not one it knows
    if width > 0 and height > 0 and width * height > limit:
        raise DatasetError(f"{path}: the image declares {width}x{height} pixels ({3 * width * height / 2**30:.1f} GiB "
                           f"decoded), above the limit of {limit:,} pixels (set {MAX_PIXELS_VARIABLE} to allow more)")


@functools.lru_cache(maxsize=64)
def _triangle_weights(in_size: int, out_size: int):
    """Pillow's bilinear filter as an (out, in) sparse matrix: support widened by the downscale factor."""
    from scipy import sparse

    scale = in_size / out_size
    width = max(scale, 1.0)
    rows, cols, values = [], [], []
    for i in range(out_size):
        centre = (i + 0.5) * scale
        first, last = max(int(centre - width + 0.5), 0), min(int(centre + width + 0.5), in_size)
        taps = np.arange(first, last)
        k = np.maximum(0.0, 1.0 - np.abs((taps - centre + 0.5) / width))
        rows += [i] * len(taps)
        cols += taps.tolist()
        values += (k / k.sum()).tolist()
    # Pillow's 8-bit path uses fixed-point coefficients, rounded half away from zero.
    fixed = np.trunc(np.asarray(values) * _ONE + np.copysign(0.5, values)).astype(np.int64)
    return sparse.csr_matrix((fixed, (rows, cols)), shape=(out_size, in_size))


def _round8(accumulated: np.ndarray) -> np.ndarray:
    return np.clip((accumulated + _ONE // 2) >> _PRECISION_BITS, 0, 255)


def resize_like_pil(rgb: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """uint8 (H, W, 3) to uint8 size_hw, as PIL.Image.resize((W, H), BILINEAR)."""
    height, width = size_hw
    x = rgb.astype(np.int64)
    if x.shape[1] != width:  # horizontal pass first, as Pillow
        columns = np.ascontiguousarray(x.transpose(1, 0, 2)).reshape(x.shape[1], -1)
        x = _round8(_triangle_weights(x.shape[1], width) @ columns).reshape(width, x.shape[0], 3).transpose(1, 0, 2)
    if x.shape[0] != height:
        x = _round8(_triangle_weights(x.shape[0], height) @ np.ascontiguousarray(x).reshape(x.shape[0], -1))
    return x.reshape(height, width, 3).astype(np.uint8)


def load_rgb(path: str | os.PathLike, size_hw: tuple[int, int], patch_size: int = 14) -> np.ndarray:
    """uint8 RGB (H, W, 3) at size_hw (each a multiple of `patch_size`)."""
    height, width = size_hw
    if height % patch_size or width % patch_size or min(height, width) < patch_size:
        raise ValueError(f"image size {height}x{width} must be positive multiples of the patch size {patch_size}")
    return resize_like_pil(read_rgb(path, min_side=patch_size), size_hw)


def to_unit_float(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float32) / np.float32(255)


def load_image(path: str | os.PathLike, size_hw: tuple[int, int], patch_size: int = 14) -> np.ndarray:
    """float32 RGB (H, W, 3) in [0, 1] at size_hw (each a multiple of `patch_size`)."""
    return to_unit_float(load_rgb(path, size_hw, patch_size))
