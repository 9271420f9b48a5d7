"""bfloat16 compute and rematerialised blocks are choices of how to compute, not of what: they must agree with
the float32, fully stored path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unipr3d_jax.config import tiny_unipr3d
from unipr3d_jax.model import UniPR3D, init_unipr3d



def _random_model(depth: int, seed: int):
    """(config, variables, images) of a random tiny model with `depth` layer pairs."""
    config = tiny_unipr3d(embed_dim=32, num_heads=2, dino_num_heads=2, depth=depth, dino_depth=1, lora_alpha=16.0)
    _, variables = init_unipr3d(config, jax.random.key(seed))
    # Non-zero adapters, so the LoRA path is exercised too.
    variables["lora"] = jax.tree.map(lambda a: jax.random.normal(jax.random.key(seed + 1), a.shape) * 0.1,
                                     variables["lora"])
    images = jax.random.uniform(jax.random.key(seed + 2), (2, 2, 28, 42, 3))
    return config, variables, images


@pytest.fixture(scope="module")
def setup():
    return _random_model(depth=1, seed=0)


def _variant(config, **changes):
    return UniPR3D(config.replace(**changes))


def test_bfloat16_compute_stays_close_to_float32(setup):
    config, variables, images = setup
    reference = jax.jit(_variant(config).apply)(variables, images)
    low = jax.jit(_variant(config, compute_dtype="bfloat16").apply)(variables, images)
    assert low.dtype == jnp.float32
    cosine = jnp.sum(reference * low, -1) / (jnp.linalg.norm(reference, axis=-1) * jnp.linalg.norm(low, axis=-1))
    assert float(cosine.min()) >= 0.999
    assert float(jnp.abs(reference - low).max()) > 1e-6  # it really computed in bfloat16


def _lora_gradients(config, variables, images, **changes):
    model = _variant(config, **changes)
    return jax.jit(jax.grad(lambda lora: jnp.sum(model.apply({**variables, "lora": lora}, images) ** 2)))(
        variables["lora"])


@pytest.fixture(scope="module")
def stored_gradients(setup):
    return _lora_gradients(*setup)


@pytest.mark.parametrize("policy", ["full", "dots"])
def test_remat_gives_the_same_gradients(setup, stored_gradients, policy):
    recomputed = _lora_gradients(*setup, remat=policy)
    for a, b in zip(jax.tree.leaves(stored_gradients), jax.tree.leaves(recomputed)):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)
    assert max(float(jnp.abs(a).max()) for a in jax.tree.leaves(stored_gradients)) > 0


def test_loaded_models_compute_in_bfloat16_on_accelerators_only(tmp_path, fixtures_dir, monkeypatch):
    from unipr3d_jax import load_unipr3d
    from unipr3d_jax.convert import main as convert_main

    target = tmp_path / "model"
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(target), "--dino-num-heads", "4"]) == 0
    assert load_unipr3d(target)[0].config.backbone.compute_dtype == "float32"  # CPU
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert load_unipr3d(target)[0].config.backbone.compute_dtype == "bfloat16"
    assert load_unipr3d(target, compute_dtype="float32")[0].config.backbone.compute_dtype == "float32"


@pytest.fixture(scope="module")
def three_pairs():
    return _random_model(depth=3, seed=3)


@pytest.mark.slow
def test_scanned_layer_pairs_compute_what_the_unrolled_ones_do(three_pairs):
    from unipr3d_jax.backbone import VGGTBackbone
    from unipr3d_jax.weights.layer_stacking import stack_layers, unstack_layers

    config, variables, images = three_pairs
    stacked = stack_layers(variables, 3)
    assert stacked["params"]["aggregator"]["layer_pairs"]["global_block"]["attn"]["qkv"]["kernel"].shape[0] == 3
    assert "frame_blocks_0" not in stacked["lora"]["aggregator"]
    assert jax.tree.all(jax.tree.map(lambda a, b: bool((a == b).all()), unstack_layers(stacked), variables))
    # The scanned model initialises to the stacked layout.
    scanned = _variant(config, scan_layers=True)
    shapes = jax.eval_shape(scanned.init, jax.random.key(0), images)
    assert jax.tree.structure(shapes) == jax.tree.structure(stacked)
    np.testing.assert_allclose(jax.jit(scanned.apply)(stacked, images), jax.jit(_variant(config).apply)(
        variables, images), atol=1e-6, rtol=0)
    # Every layer's output, and a subset, from the backbone alone.
    backbone = {k: v["aggregator"] for k, v in variables.items()}
    scanned_backbone = jax.jit(VGGTBackbone(config.backbone.replace(scan_layers=True)).apply,
                               static_argnames="return_layers")
    unrolled_backbone = jax.jit(VGGTBackbone(config.backbone).apply, static_argnames="return_layers")
    for layers in ("all", (0, 2)):
        ours = scanned_backbone(stack_layers(backbone, 3), images, return_layers=layers)["layers"]
        reference = unrolled_backbone(backbone, images, return_layers=layers)["layers"]
        np.testing.assert_allclose(ours, reference, atol=1e-6, rtol=0)


@pytest.mark.slow
def test_scanned_and_rematerialised_gradients_equal_the_unrolled_ones(three_pairs):
    from unipr3d_jax.weights.layer_stacking import stack_layers

    config, variables, images = three_pairs
    reference = _lora_gradients(config, variables, images)
    ours = _lora_gradients(config, stack_layers(variables, 3), images, scan_layers=True, remat="full")
    flat = stack_layers({"lora": {"aggregator": reference["aggregator"]}}, 3)["lora"]
    for a, b in zip(jax.tree.leaves(flat), jax.tree.leaves(ours)):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)
