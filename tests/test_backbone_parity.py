"""The Flax backbone against golden outputs of the PyTorch VGGT code (tests/fixtures/README: vggt_tiny*)."""

import jax
import numpy as np
import pytest
from safetensors.numpy import load_file

from unipr3d_jax import load_backbone
from unipr3d_jax.attention import patch_positions, rope_2d
from unipr3d_jax.dinov2 import interpolate_pos_embed
from unipr3d_jax.images import IMAGENET_MEAN, IMAGENET_STD

BOUND = 2e-5  # the reference's own float64-vs-float32 spread is 7e-6; a LayerNorm eps slip moves outputs 6.5e-5
CASES = ("s3", "s1", "portrait")


@pytest.fixture(scope="module")
def golden(fixtures_dir):
    return load_file(fixtures_dir / "vggt_tiny_io.safetensors")


@pytest.fixture(scope="module")
def backbone(fixtures_dir):
    return load_backbone(fixtures_dir / "vggt_tiny.safetensors")


@pytest.fixture(scope="module")
def outputs(backbone, golden):
    model, variables = backbone
    forward = jax.jit(lambda v, x: model.apply(v, x, return_layers="all"))
    return {case: jax.device_get(forward(variables, _images(golden, case))) for case in CASES}


def _images(golden, case):
    return np.transpose(golden[f"{case}.images"], (0, 1, 3, 4, 2))  # (B, S, 3, H, W) -> (B, S, H, W, 3)


# Bicubic sums of values up to 2.2 (one float32 step there: 2.4e-7) against PyTorch's; how XLA orders them depends
# on the CPU: 2.4e-6 with --xla_cpu_max_isa=AVX, under 1e-6 natively.
POS_EMBED_BOUND = 5e-6


def _max_err(actual, expected):
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    return float(np.abs(actual - expected).max())


@pytest.mark.parametrize("case", CASES)
def test_normalised_input(golden, case):
    images = _images(golden, case)
    normalised = (images - np.float32(IMAGENET_MEAN)) / np.float32(IMAGENET_STD)
    expected = np.transpose(golden[f"{case}.dino_input"], (0, 2, 3, 1))
    assert _max_err(normalised.reshape(expected.shape), expected) <= 1e-6


@pytest.mark.parametrize("case", CASES)
def test_dinov2_outputs(outputs, golden, case):
    out = outputs[case]
    batch_frames = golden[f"{case}.dino.x_norm_clstoken"].shape[0]
    for ours, theirs in (("dino_cls", "x_norm_clstoken"), ("dino_registers", "x_norm_regtokens"),
                         ("dino_patches", "x_norm_patchtokens")):
        value = out[ours].reshape((batch_frames,) + out[ours].shape[2:])
        assert _max_err(value, golden[f"{case}.dino.{theirs}"]) <= BOUND, ours


@pytest.mark.parametrize("case", CASES)
def test_every_aggregator_layer(outputs, golden, case):
    assert int(outputs[case]["patch_start_idx"]) == 5
    assert _max_err(outputs[case]["layers"], golden[f"{case}.output_list"]) <= BOUND


@pytest.mark.parametrize("case", CASES)
def test_pos_embed_interpolation(backbone, golden, case):
    pos_embed = backbone[1]["params"]["patch_embed"]["pos_embed"]
    _, _, _, height, width = golden[f"{case}.images"].shape
    ours = interpolate_pos_embed(pos_embed, (height // 14, width // 14), (height, width))
    assert _max_err(ours, golden[f"{case}.pos_embed_interp"]) <= POS_EMBED_BOUND


@pytest.mark.parametrize("grid", ["26x37", "40x45", "37x37", "5x7"])
def test_pos_embed_other_grids(backbone, golden, grid):
    pos_embed = backbone[1]["params"]["patch_embed"]["pos_embed"]
    gh, gw = map(int, grid.split("x"))
    ours = interpolate_pos_embed(pos_embed, (gh, gw), (gh * 14, gw * 14))
    assert _max_err(ours, golden[f"pos_interp.{grid}"]) <= POS_EMBED_BOUND


@pytest.mark.parametrize("case", CASES)
def test_rope_positions_and_rotation(golden, case):
    positions = golden[f"{case}.pos"]  # (B*S, T, 2)
    _, _, _, height, width = golden[f"{case}.images"].shape
    ours = patch_positions(height // 14, width // 14, 5)
    np.testing.assert_array_equal(np.broadcast_to(ours, positions.shape), positions)
    q = np.transpose(golden[f"{case}.rope.q_in"], (0, 2, 1, 3))  # (B*S, heads, T, d) -> (B*S, T, heads, d)
    rotated = np.transpose(np.asarray(rope_2d(q, positions, 100.0)), (0, 2, 1, 3))
    assert _max_err(rotated, golden[f"{case}.rope.q_out"]) <= 1e-5
