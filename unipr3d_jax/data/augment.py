"""RandAugment as the reference trains with it (torchvision's `RandAugment(num_ops=3)`, magnitude 9 of 31 bins,
bilinear, black fill), on uint8 RGB arrays, drawn independently for every image (every frame of a sequence).

The photometric operations follow Pillow's ImageEnhance / ImageOps, which torchvision applies to PIL images; the
geometric ones are the same affine maps through OpenCV's bilinear warp.
"""

from __future__ import annotations

import cv2
import numpy as np

NUM_BINS = 31
OPERATIONS = ("identity", "shear_x", "shear_y", "translate_x", "translate_y", "rotate", "brightness", "color",
              "contrast", "sharpness", "posterize", "solarize", "autocontrast", "equalize")
_SIGNED = {"shear_x", "shear_y", "translate_x", "translate_y", "rotate", "brightness", "color", "contrast",
           "sharpness"}


def magnitude_of(operation: str, magnitude: int, height: int, width: int) -> float:
    """torchvision's magnitude tables at bin `magnitude` of 31."""
    fraction = magnitude / (NUM_BINS - 1)
    if operation in ("shear_x", "shear_y"):
        return 0.3 * fraction
    if operation == "translate_x":
        return 150.0 / 331.0 * width * fraction
    if operation == "translate_y":
        return 150.0 / 331.0 * height * fraction
    if operation == "rotate":
        return 30.0 * fraction
    if operation in ("brightness", "color", "contrast", "sharpness"):
        return 0.9 * fraction
    if operation == "posterize":
        return float(8 - int(round(magnitude / ((NUM_BINS - 1) / 4))))
    if operation == "solarize":  # the threshold in 8-bit levels
        return 255.0 * (1.0 - fraction)
    return 0.0


def _blend(degenerate: np.ndarray, image: np.ndarray, factor: float) -> np.ndarray:
    # Pillow's ImageEnhance: degenerate + factor * (image - degenerate), clipped to 8 bits.
    out = degenerate.astype(np.float32) + factor * (image.astype(np.float32) - degenerate.astype(np.float32))
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)  # Pillow rounds when blending


def _grayscale(image: np.ndarray) -> np.ndarray:
    # Pillow's L conversion: (299 R + 587 G + 114 B) / 1000 with rounding.
    r, g, b = (image[..., i].astype(np.int32) for i in range(3))
    return ((r * 19595 + g * 38470 + b * 7471 + 0x8000) >> 16).astype(np.uint8)


def _affine(image: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    height, width = image.shape[:2]
    return cv2.warpAffine(image, matrix, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=(0, 0, 0))


def _equalize_channel(channel: np.ndarray) -> np.ndarray:
    """Pillow's ImageOps.equalize for one band: a lookup table from the cumulative histogram, with the step
    computed without the last occupied bin."""
    histogram = np.bincount(channel.ravel(), minlength=256)
    occupied = histogram[histogram > 0]
    step = (occupied.sum() - occupied[-1]) // 255 if len(occupied) > 1 else 0
    if not step:
        return channel
    lut = (step // 2 + np.concatenate([[0], np.cumsum(histogram)[:-1]])) // step
    return np.clip(lut, 0, 255).astype(np.uint8)[channel]


def apply(image: np.ndarray, operation: str, value: float) -> np.ndarray:
    """One operation with a signed magnitude `value` on uint8 RGB (H, W, 3)."""
    height, width = image.shape[:2]
    if operation == "identity":
        return image
    if operation == "shear_x":  # torchvision shears about the top-left corner
        return _affine(image, np.float32([[1, value, 0], [0, 1, 0]]))
    if operation == "shear_y":
        return _affine(image, np.float32([[1, 0, 0], [value, 1, 0]]))
    if operation == "translate_x":
        return _affine(image, np.float32([[1, 0, int(value)], [0, 1, 0]]))
    if operation == "translate_y":
        return _affine(image, np.float32([[1, 0, 0], [0, 1, int(value)]]))
    if operation == "rotate":  # counter-clockwise about the centre, as torchvision
        return _affine(image, cv2.getRotationMatrix2D((width * 0.5, height * 0.5), value, 1.0))
    if operation == "brightness":
        return _blend(np.zeros_like(image), image, 1.0 + value)
    if operation == "color":
        return _blend(np.repeat(_grayscale(image)[..., None], 3, axis=-1), image, 1.0 + value)
    if operation == "contrast":
        mean = int(_grayscale(image).mean() + 0.5)
        return _blend(np.full_like(image, mean), image, 1.0 + value)
    if operation == "sharpness":
        smooth = cv2.filter2D(image, -1, np.float32([[1, 1, 1], [1, 5, 1], [1, 1, 1]]) / 13.0,
                              borderType=cv2.BORDER_REPLICATE)
        smooth[0], smooth[-1], smooth[:, 0], smooth[:, -1] = image[0], image[-1], image[:, 0], image[:, -1]
        return _blend(smooth, image, 1.0 + value)
    if operation == "posterize":
        bits = int(value)
        return image & np.uint8((0xFF << (8 - bits)) & 0xFF)
    if operation == "solarize":
        return np.where(image >= value, 255 - image, image).astype(np.uint8)
    if operation == "autocontrast":
        low = image.min(axis=(0, 1), keepdims=True).astype(np.float32)
        high = image.max(axis=(0, 1), keepdims=True).astype(np.float32)
        scale = np.where(high > low, 255.0 / np.maximum(high - low, 1), 1.0)
        return np.clip((image - np.where(high > low, low, 0)) * scale, 0, 255).astype(np.uint8)
    if operation == "equalize":
        return np.stack([_equalize_channel(image[..., c]) for c in range(3)], axis=-1)
    raise ValueError(f"unknown operation {operation!r}; one of {OPERATIONS}")


def rand_augment(image: np.ndarray, rng: np.random.Generator, num_ops: int = 3, magnitude: int = 9) -> np.ndarray:
    """`num_ops` operations drawn uniformly (with repetition), each signed at random where torchvision does."""
    height, width = image.shape[:2]
    for _ in range(num_ops):
        operation = OPERATIONS[rng.integers(len(OPERATIONS))]
        value = magnitude_of(operation, magnitude, height, width)
        if operation in _SIGNED and rng.random() < 0.5:
            value = -value
        image = apply(image, operation, value)
    return image
