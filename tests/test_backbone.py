"""Backbone behaviour beyond parity: input checks, frame masks, layer selection, random initialisation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numerics import FLOAT32_ATOL

from unipr3d_jax import init_backbone, load_backbone, preset
from unipr3d_jax.attention import dot_product_attention
from unipr3d_jax.backbone import resolve_layers
from unipr3d_jax.data.decode import to_unit_float
from unipr3d_jax.images import check_image_range, to_unit_interval


@pytest.fixture(scope="module")
def backbone(fixtures_dir):
    return load_backbone(fixtures_dir / "vggt_tiny.safetensors")


def _images(batch, frames, height=28, width=42, seed=0):
    return np.random.default_rng(seed).uniform(size=(batch, frames, height, width, 3)).astype(np.float32)


@pytest.mark.parametrize("images, message", [
    (np.zeros((2, 28, 28, 3), np.float32), "batch, frames, height, width, 3"),
    (np.zeros((1, 1, 28, 28, 4), np.float32), "batch, frames, height, width, 3"),
    (np.zeros((1, 1, 28, 28, 3), np.float16), "uint8 .0-255. or float32"),
    (np.zeros((1, 1, 28, 28, 3), np.int32), "uint8 .0-255. or float32"),
    (np.zeros((1, 1, 30, 28, 3), np.float32), "multiples of the patch size 14"),
    (np.zeros((1, 1, 28, 0, 3), np.float32), "multiples of the patch size 14"),
])
def test_bad_images_raise_at_trace_time(backbone, images, message):
    model, variables = backbone
    with pytest.raises(ValueError, match=message):
        jax.eval_shape(model.apply, variables, images)


def test_uint8_images_become_the_levels_the_host_divides_to_and_the_same_outputs(backbone):
    levels = np.arange(256, dtype=np.uint8)
    np.testing.assert_array_equal(np.asarray(jax.jit(to_unit_interval)(levels)), to_unit_float(levels))
    model, variables = backbone
    rgb = np.random.default_rng(3).integers(0, 256, (1, 2, 28, 42, 3), dtype=np.uint8)
    apply = jax.jit(model.apply)
    as_uint8, as_float = jax.tree.leaves(apply(variables, rgb)), jax.tree.leaves(apply(variables, to_unit_float(rgb)))
    assert len(as_uint8) == len(as_float) > 0
    for a, b in zip(as_uint8, as_float):  # two programs: a tolerance
        np.testing.assert_allclose(a, b, atol=FLOAT32_ATOL, rtol=0)


@pytest.mark.parametrize("values, message", [(255.0, r"\[0, 1\]"), (-0.5, r"\[0, 1\]"), (np.nan, "NaN")])
def test_host_range_check(values, message):
    images = _images(1, 1)
    images[0, 0, 0, 0, 0] = values
    with pytest.raises(ValueError, match=message):
        check_image_range(images)
    check_image_range(_images(1, 1))


def test_padded_frames_are_invisible_to_real_ones(backbone):
    model, variables = backbone
    real = _images(2, 2)
    padded = np.concatenate([real, _images(2, 1, seed=5)], axis=1)
    mask = jnp.array([[True, True, False]] * 2)
    forward = jax.jit(lambda v, x, m: model.apply(v, x, frame_mask=m, return_layers="all"))
    unpadded = jax.jit(lambda v, x: model.apply(v, x, return_layers="all"))(variables, real)
    masked = forward(variables, padded, mask)
    np.testing.assert_allclose(masked["layers"][:, :, :2], unpadded["layers"], atol=2e-5)
    unmasked = forward(variables, padded, jnp.ones((2, 3), bool))
    assert np.abs(unmasked["layers"][:, :, :2] - unpadded["layers"]).max() > 1e-2


def test_frame_mask_is_checked(backbone):
    model, variables = backbone
    with pytest.raises(ValueError, match="frame_mask must be boolean"):
        model.apply(variables, _images(1, 2), frame_mask=jnp.ones((1, 3), bool))


def test_layer_selection(backbone):
    model, variables = backbone
    images = _images(1, 2)
    apply = jax.jit(model.apply, static_argnames="return_layers")
    everything = apply(variables, images, return_layers="all")["layers"]
    for selection, expected in ((None, everything[-1:]), ((1, 0), everything[::-1]), ((-2,), everything[:1])):
        got = apply(variables, images, return_layers=selection)["layers"]  # another program than "all"
        np.testing.assert_allclose(got, expected, rtol=0, atol=FLOAT32_ATOL, err_msg=str(selection))
    assert resolve_layers([-2], 2) == (0,)  # any sequence
    with pytest.raises(ValueError, match="not a layer index"):
        model.apply(variables, images, return_layers=(2,))


def test_first_frame_gets_its_own_token_slot(backbone):
    """A sequence's anchor differs from the same image placed later: slot 0 vs slot 1 of the learned tokens."""
    model, variables = backbone
    a, b = _images(1, 1, seed=1), _images(1, 1, seed=2)
    apply = jax.jit(model.apply)  # one program for both orders
    ab = apply(variables, np.concatenate([a, b], axis=1))["layers"][0, 0]
    ba = apply(variables, np.concatenate([b, a], axis=1))["layers"][0, 0]
    assert np.abs(ab[0] - ba[1]).max() > 1e-2


def test_attention_rejects_wrong_layout():
    q = jnp.zeros((2, 10, 4, 16))
    with pytest.raises(ValueError, match="batch, tokens, heads, head_dim"):
        dot_product_attention(q, jnp.zeros((2, 4, 10, 16)), jnp.zeros((2, 4, 10, 16)))


def test_random_init_matches_config_and_converter_tree():
    from flax import traverse_util

    from unipr3d_jax.model import variable_shapes

    config = preset("tiny", depth=3)
    model, variables = init_backbone(config, jax.random.key(0))
    shapes = {p: tuple(a.shape) for p, a in traverse_util.flatten_dict(variables).items()}
    assert shapes == variable_shapes(config)
    assert shapes[("params", "frame_blocks_2", "mlp", "fc1", "kernel")] == (64, 256)
    out = jax.jit(model.apply)(variables, _images(1, 2))
    assert out["layers"].shape == (1, 1, 2, 5 + 6, 128)
    assert np.isfinite(out["layers"]).all()


def test_variable_shapes_are_those_of_the_initialised_variables_in_either_layout():
    """variable_shapes traces the scanned layout and splits it: the shapes of both layouts, of the backbone and of
    the whole model with its LoRA collection, are those that init gives (traced in the layout asked for)."""
    from flax import traverse_util

    from unipr3d_jax.config import tiny_unipr3d
    from unipr3d_jax.model import init_unipr3d, variable_shapes

    for scan_layers in (False, True):
        backbone = preset("tiny", depth=3, scan_layers=scan_layers)
        model = tiny_unipr3d(depth=3, scan_layers=scan_layers)
        for config, init in ((backbone, init_backbone), (model, init_unipr3d)):
            variables = jax.eval_shape(lambda key: init(config, key)[1], jax.random.key(0))
            expected = {p: tuple(a.shape) for p, a in traverse_util.flatten_dict(variables).items()}
            assert variable_shapes(config) == expected, (type(config).__name__, scan_layers)
