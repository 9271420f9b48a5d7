"""Properties of the UniPR-3D descriptor on a small random model: padding, norms, frame order, LoRA, dropout."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from unipr3d_jax import init_unipr3d, merge_lora, tiny_unipr3d
from unipr3d_jax.model import inference_form
from unipr3d_jax.heads import SaladHead

CONFIG = tiny_unipr3d()
HEADS = CONFIG.heads
H, W = 42, 56  # 3 x 4 = 12 patches per frame, more than the 8 clusters
OT = HEADS.num_clusters * HEADS.cluster_dim


@pytest.fixture(scope="module")
def model_and_variables():
    model, variables = init_unipr3d(CONFIG, jax.random.key(0))
    # Non-zero adapters (lora_B starts at zero), so that every LoRA path is exercised.
    leaves, tree = jax.tree.flatten(variables["lora"])
    keys = jax.random.split(jax.random.key(1), len(leaves))
    variables = dict(variables, lora=jax.tree.unflatten(
        tree, [jax.random.normal(k, x.shape) * 0.3 for k, x in zip(keys, leaves)]))
    return model, variables


@pytest.fixture(scope="module")
def describe(model_and_variables):
    model, variables = model_and_variables
    return jax.jit(lambda images, mask=None: model.apply(variables, images, frame_mask=mask))


def _images(batch, frames, seed=0):
    return jax.random.uniform(jax.random.key(seed), (batch, frames, H, W, 3))


@pytest.mark.slow
def test_padding_invariance_for_mixed_lengths(describe):
    lengths = [1, 3, 5]
    sequences = [_images(1, n, seed=n) for n in lengths]
    padded = jnp.concatenate([jnp.pad(s, ((0, 0), (0, 5 - s.shape[1]), (0, 0), (0, 0), (0, 0)),
                                      constant_values=0.7) for s in sequences])
    mask = jnp.arange(5)[None, :] < jnp.asarray(lengths)[:, None]
    together = describe(padded, mask)
    for i, sequence in enumerate(sequences):
        np.testing.assert_allclose(together[i], describe(sequence)[0], atol=1e-5, rtol=0,
                                   err_msg=f"sequence of {lengths[i]} frames")
    unmasked = describe(padded, jnp.ones_like(mask))
    assert np.abs(unmasked[0] - together[0]).max() > 1e-3  # the padding would matter without the mask


def test_block_norms(describe):
    descriptor = np.asarray(describe(_images(2, 4)))
    m, t = HEADS.num_clusters, HEADS.token_dim
    for start in (0, OT + t):  # geo patch OT, dino patch OT: feature-major (cluster_dim, clusters)
        block = descriptor[:, start:start + OT].reshape(2, HEADS.cluster_dim, m)
        np.testing.assert_allclose(np.linalg.norm(block, axis=1), 1.0, atol=1e-5)
    for start in (OT, 2 * OT + t, 2 * OT + 2 * t):
        np.testing.assert_allclose(np.linalg.norm(descriptor[:, start:start + t], axis=1), 1.0, atol=1e-5)
    assert descriptor.shape == (2, CONFIG.descriptor_dim)
    np.testing.assert_allclose(np.linalg.norm(descriptor, axis=1), np.sqrt(2 * m + 3), atol=1e-4)


def test_frame_order(describe):
    images = _images(2, 4, seed=3)
    base = np.asarray(describe(images))
    geo, dino = slice(0, OT + HEADS.token_dim), slice(OT + HEADS.token_dim, None)
    new_anchor = np.asarray(describe(images[:, [2, 0, 3, 1]]))
    np.testing.assert_allclose(new_anchor[:, dino], base[:, dino], atol=1e-5)  # per-frame encoder, order-free pooling
    assert np.abs(new_anchor[:, geo] - base[:, geo]).max() > 1e-3  # the anchor frame changed
    same_anchor = np.asarray(describe(images[:, [0, 3, 1, 2]]))
    np.testing.assert_allclose(same_anchor, base, atol=1e-5)  # later frames share one slot and one position set


def test_masked_first_frame(model_and_variables, describe):
    model, variables = model_and_variables
    mask = np.array([[True, True], [False, True]])
    with pytest.raises(ValueError, match=r"sequence\(s\) \[1\] have their first frame masked"):
        model.apply(variables, _images(2, 2), frame_mask=jnp.asarray(mask))
    traced = np.asarray(describe(_images(2, 2), jnp.asarray(mask)))  # values unknown under jit: NaN, not a guess
    assert np.isfinite(traced[0]).all() and np.isnan(traced[1]).all()


def test_lora_merge_gives_the_same_descriptor(model_and_variables):
    model, variables = model_and_variables
    merged = merge_lora(model, variables)
    assert "lora" not in merged
    images = _images(2, 2, seed=5)
    apply = jax.jit(model.apply)
    np.testing.assert_allclose(apply(merged, images), apply(variables, images), atol=1e-5)
    without = apply({"params": variables["params"]}, images)
    assert np.abs(without - apply(variables, images)).max() > 1e-3
    with pytest.raises(ValueError, match="nothing to merge"):
        merge_lora(model, merged)


def test_the_inference_form_folds_the_adapters_and_describes_the_same(model_and_variables):
    """What the Describer runs: no adapters left, the same descriptors; a model without adapters is kept as it is."""
    model, variables = model_and_variables
    described_model, described = inference_form(model, variables)
    assert "lora" not in described and described_model.config.backbone.lora_rank == 0
    assert described_model.config.replace(lora_rank=model.config.backbone.lora_rank) == model.config
    images = _images(2, 2, seed=6)
    np.testing.assert_allclose(jax.jit(described_model.apply)(described, images),
                               jax.jit(model.apply)(variables, images), atol=1e-5)
    assert inference_form(described_model, described) == (described_model, described)


def test_the_inference_form_stores_the_weights_its_bfloat16_layers_cast():
    """Dense and convolution layers computing in bfloat16 get their kernels and biases stored in it (each cast them
    on every call); norms and the float32 heads keep theirs; the descriptors are the same."""
    model, variables = init_unipr3d(tiny_unipr3d(lora_rank=0, compute_dtype="bfloat16"), jax.random.key(3))
    described_model, described = inference_form(model, variables)
    stored = {"/".join(path): leaf.dtype for path, leaf in traverse_util.flatten_dict(described["params"]).items()}
    assert stored["aggregator/frame_blocks_0/attn/qkv/kernel"] == jnp.bfloat16
    assert stored["aggregator/patch_embed/patch_embed/proj/kernel"] == jnp.bfloat16  # DINOv2's patch convolution
    assert stored["aggregator/frame_blocks_0/norm1/scale"] == jnp.float32
    assert all(dtype == jnp.float32 for name, dtype in stored.items() if "salad_head" in name)
    images = _images(2, 2, seed=7)
    np.testing.assert_allclose(np.asarray(jax.jit(described_model.apply)(described, images), np.float32),
                               np.asarray(jax.jit(model.apply)(variables, images), np.float32), atol=1e-6, rtol=0)


@pytest.mark.slow
def test_dropout_needs_an_rng_and_training_gradients_are_finite(model_and_variables):
    model, variables = model_and_variables
    images = _images(2, 2, seed=6)
    with pytest.raises(Exception, match="dropout"):
        model.apply(variables, images, deterministic=False)

    def loss(trainable, rng):
        out = model.apply({"params": trainable["params"], "lora": trainable["lora"]}, images, deterministic=False,
                          rngs={"dropout": rng})
        return jnp.sum(out * jnp.linspace(-1, 1, out.shape[-1]))

    value_and_grad = jax.jit(jax.value_and_grad(loss))
    first, grads = value_and_grad(variables, jax.random.key(7))
    assert value_and_grad(variables, jax.random.key(8))[0] != first
    assert value_and_grad(variables, jax.random.key(7))[0] == first
    flat = jax.tree.leaves(grads)
    assert all(np.isfinite(g).all() for g in flat)
    assert np.abs(grads["lora"]["aggregator"]["global_blocks_1"]["mlp"]["fc2"]["lora_A"]).max() > 0


@pytest.mark.parametrize("scale", [1e4, -1e4, 1e-6])
def test_heads_stay_finite_for_extreme_tokens(scale):
    head = SaladHead(HEADS, patch_start_idx=5, use_first_token=True)
    tokens = jax.random.normal(jax.random.key(9), (2, 2, 5 + 12, 24)) * scale
    variables = jax.jit(head.init)(jax.random.key(10), tokens)
    out, grad = jax.jit(jax.value_and_grad(lambda t: head.apply(variables, t).sum()))(tokens)
    assert np.isfinite(out) and np.isfinite(grad).all()


@pytest.mark.slow
def test_assignment_maps_follow_the_dustbin_and_the_frame_mask(model_and_variables):
    from unipr3d_jax.inspection import patch_assignment_maps

    model, variables = model_and_variables
    images = np.asarray(_images(2, 3, seed=4))
    mask = np.array([[True, True, True], [True, True, False]])
    maps = patch_assignment_maps(model, variables, images, mask)
    assert set(maps) == {"2d", "3d"} and maps["3d"].shape == (2, 3, H // 14, W // 14)
    for m in maps.values():
        assert m.min() >= 0.0 and m.max() <= 1.0 + 1e-6
        assert np.all(m[1, 2] == 0.0) and np.all(m[~mask] == 0.0)  # padded frames get no mass
        assert m[mask].std() > 1e-4  # patches differ
    # The clusters' rows of the transport plan carry one unit each (the dustbin takes the rest): the maps of a
    # sequence sum to the number of clusters, up to the few Sinkhorn iterations.
    for m in maps.values():
        np.testing.assert_allclose(m.sum(axis=(1, 2, 3)), HEADS.num_clusters, rtol=0.02)


def test_loaded_variables_are_shaped_not_drawn_and_the_others_are_those_of_a_whole_init():
    from flax import traverse_util

    whole = traverse_util.flatten_dict(init_unipr3d(CONFIG, jax.random.key(0))[1])
    loaded = (("params", "aggregator"), ("params", "geo_salad_head"))
    part = traverse_util.flatten_dict(init_unipr3d(CONFIG, jax.random.key(0), loaded=loaded)[1])
    assert part.keys() == whole.keys()
    drawn = [path for path in part if path[:2] not in loaded]
    assert ("lora", "aggregator") in {path[:2] for path in drawn}  # the adapters of a loaded aggregator are drawn
    for path, value in part.items():
        if path in drawn:  # by another program than the whole init: within rounding
            np.testing.assert_allclose(value, whole[path], rtol=1e-6, atol=1e-7, err_msg="/".join(path))
        else:
            assert isinstance(value, jax.ShapeDtypeStruct), "/".join(path)
            assert (value.shape, value.dtype) == (whole[path].shape, whole[path].dtype), "/".join(path)
