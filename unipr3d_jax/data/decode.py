"""Image files to float32 RGB in [0, 1] at the model's size, resampled as the reference's pipeline does.

Files are decoded by OpenCV (with the checks below) and resized by Pillow itself with `BILINEAR`, as the reference
resizes: for downscaling an antialiased triangle filter with 8-bit rounding after each pass. OpenCV's INTER_AREA is
off by up to 21 levels and INTER_LINEAR by up to 54 on real photographs (benchmarks/README.md).
"""

from __future__ import annotations

import io
import os

import imagesize
import numpy as np

from unipr3d_jax.data.records import DatasetError
from unipr3d_jax.locations import location

_JPEG_START, _JPEG_END = b"\xff\xd8", b"\xff\xd9"
# Pillow's decompression-bomb limit: a small file can declare a huge image; refused before it is decoded.
DEFAULT_MAX_IMAGE_PIXELS = 89_478_485
MAX_PIXELS_VARIABLE = "UNIPR3D_MAX_IMAGE_PIXELS"


def read_rgb(path: str | os.PathLike, min_side: int = 1) -> np.ndarray:
    """uint8 (H, W, 3) RGB of an image file (see `decode_rgb`)."""
    path = location(path, "image")
    try:
        data = path.read_bytes()
    except OSError as error:
        raise DatasetError(f"{path}: cannot read ({error.strerror or error})") from error
    return decode_rgb(data, path, min_side)


def decode_rgb(data: bytes, path: str | os.PathLike, min_side: int = 1) -> np.ndarray:
    """uint8 (H, W, 3) RGB from the bytes of any image OpenCV decodes (grayscale, RGBA and palette files become RGB;
    alpha is dropped as Pillow's convert("RGB") does). EXIF orientation is ignored, as Pillow ignores it. `path`
    names the image in errors."""
    import cv2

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


def _check_declared_size(path, data: bytes) -> None:
    """Refuses an image whose header declares more pixels than the limit ($UNIPR3D_MAX_IMAGE_PIXELS, default
    Pillow's), before decoding allocates them."""
    limit = int(os.environ.get(MAX_PIXELS_VARIABLE, DEFAULT_MAX_IMAGE_PIXELS))
    width, height = imagesize.get(io.BytesIO(data))  # (-1, -1) when the header is not one it knows
    if width > 0 and height > 0 and width * height > limit:
        raise DatasetError(f"{path}: the image declares {width}x{height} pixels ({3 * width * height / 2**30:.1f} GiB "
                           f"decoded), above the limit of {limit:,} pixels (set {MAX_PIXELS_VARIABLE} to allow more)")


def resize_rgb(rgb: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """uint8 (H, W, 3) to uint8 size_hw by PIL.Image.resize((W, H), BILINEAR), as the reference resizes."""
    from PIL import Image

    height, width = size_hw
    return np.asarray(Image.fromarray(rgb).resize((width, height), Image.BILINEAR))


def check_model_size(size_hw: tuple[int, int], patch_size: int = 14) -> None:
    height, width = size_hw
    if height % patch_size or width % patch_size or min(height, width) < patch_size:
        raise ValueError(f"image size {height}x{width} must be positive multiples of the patch size {patch_size}")


def load_rgb(path: str | os.PathLike, size_hw: tuple[int, int], patch_size: int = 14) -> np.ndarray:
    """uint8 RGB (H, W, 3) at size_hw (each a multiple of `patch_size`)."""
    check_model_size(size_hw, patch_size)
    return resize_rgb(read_rgb(path, min_side=patch_size), size_hw)


def to_unit_float(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float32) / np.float32(255)


def load_image(path: str | os.PathLike, size_hw: tuple[int, int], patch_size: int = 14) -> np.ndarray:
    """float32 RGB (H, W, 3) in [0, 1] at size_hw (each a multiple of `patch_size`)."""
    return to_unit_float(load_rgb(path, size_hw, patch_size))
