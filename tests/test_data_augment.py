"""RandAugment operations against Pillow's, which torchvision's RandAugment applies to PIL images."""

import numpy as np
import pytest
from PIL import Image, ImageEnhance, ImageOps

from unipr3d_jax.data.augment import OPERATIONS, apply, magnitude_of, rand_augment


@pytest.fixture(scope="module")
def image():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:48, 0:64]
    base = np.stack([xx * 3, yy * 4, (xx + yy) * 2], axis=-1) + rng.normal(0, 25, (48, 64, 3))
    return np.clip(base, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("operation, pillow", [
    ("brightness", lambda im, v: ImageEnhance.Brightness(im).enhance(1 + v)),
    ("color", lambda im, v: ImageEnhance.Color(im).enhance(1 + v)),
    ("contrast", lambda im, v: ImageEnhance.Contrast(im).enhance(1 + v)),
    ("sharpness", lambda im, v: ImageEnhance.Sharpness(im).enhance(1 + v)),
    ("posterize", lambda im, v: ImageOps.posterize(im, int(v))),
    ("solarize", lambda im, v: ImageOps.solarize(im, v)),
    ("autocontrast", lambda im, v: ImageOps.autocontrast(im)),
    ("equalize", lambda im, v: ImageOps.equalize(im)),
])
@pytest.mark.parametrize("sign", [1, -1])
def test_photometric_operations_match_pillow(image, operation, pillow, sign):
    value = magnitude_of(operation, 9, 48, 64) * (sign if operation in ("brightness", "color", "contrast",
                                                                        "sharpness") else 1)
    ours = apply(image, operation, value).astype(int)
    reference = np.asarray(pillow(Image.fromarray(image), value)).astype(int)
    assert np.abs(ours - reference).max() <= 1


@pytest.mark.parametrize("operation, inverse", [
    ("shear_x", lambda v: (1, -v, 0, 0, 1, 0)),
    ("translate_y", lambda v: (1, 0, 0, 0, 1, -int(v))),
])
def test_geometric_operations_match_pillow_affine(image, operation, inverse):
    value = magnitude_of(operation, 9, 48, 64)
    ours = apply(image, operation, value).astype(int)
    reference = np.asarray(Image.fromarray(image).transform((64, 48), Image.AFFINE, inverse(value),
                                                            Image.BILINEAR, fillcolor=0)).astype(int)
    assert np.abs(ours - reference)[2:-2, 2:-2].mean() < 2


def test_rotation_turns_counter_clockwise(image):
    ours = apply(image, "rotate", 9.0).astype(int)
    reference = np.asarray(Image.fromarray(image).rotate(9.0, Image.BILINEAR)).astype(int)
    wrong_way = np.asarray(Image.fromarray(image).rotate(-9.0, Image.BILINEAR)).astype(int)
    assert np.abs(ours - reference).mean() < np.abs(ours - wrong_way).mean() / 3


def test_rand_augment_draws_three_operations_per_image(image):
    outputs = [rand_augment(image, np.random.default_rng(seed)) for seed in range(20)]
    assert sum(not np.array_equal(o, image) for o in outputs) >= 15
    np.testing.assert_array_equal(rand_augment(image, np.random.default_rng(3)), outputs[3])
    assert len(OPERATIONS) == 14
