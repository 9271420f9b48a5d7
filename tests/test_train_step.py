"""The train step: data parallelism over 8 simulated devices (and parameter sharding) changes nothing but float32
rounding; non-finite micro-batches change nothing; accumulation applies one update per k micro-batches."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from ml_collections import ConfigDict

from unipr3d_jax.config import tiny_unipr3d
from unipr3d_jax.model import UniPR3D, init_unipr3d
from unipr3d_jax.training.optimizer import learning_rate_schedule, make_optimizer, trainable_paths
from unipr3d_jax.sharding import global_batch, make_mesh, put_on_mesh
from unipr3d_jax.training.step import compile_train_step, loss_function, new_state

# A large eps: Adam divides by sqrt(v), which would blow the rounding noise of near-zero gradients up to +-lr.
OPTIMIZER = ConfigDict(dict(learning_rate=1e-2, weight_decay=1e-2, b1=0.9, b2=0.999, eps=0.1, schedule="linear",
                            end_factor=0.2, decay_steps=10, warmup_epochs=0.5, total_steps=0))
TRIPLET = ConfigDict(dict(name="semi_hard_triplet", margin=0.1))


@pytest.fixture(scope="module")
def setup():
    config = tiny_unipr3d(embed_dim=32, num_heads=2, dino_num_heads=2, depth=1, dino_depth=1, lora_rank=2,
                          lora_alpha=16.0)
    _, variables = init_unipr3d(config, jax.random.key(0))
    model = UniPR3D(config)
    # 8 queries, each [query, 2 positives, 1 negative], sequences of 2 frames of 28x42.
    images = np.asarray(jax.random.uniform(jax.random.key(1), (3, 8, 4, 2, 28, 42, 3)))
    return model, variables, images


_compiled = {}


def _train(model, variables, images, mesh, accumulation=2, groups=("heads", "lora")):
    """Trains on each batch in turn; the compiled step is shared by every call with the same mesh and optimiser."""
    optimizer = make_optimizer(OPTIMIZER, learning_rate_schedule(OPTIMIZER, 1), accumulation)
    paths = trainable_paths(variables, groups)
    state = jax.tree.map(jnp.array, new_state(variables, optimizer, paths, seed=5))  # donated: copy
    state = put_on_mesh(mesh, state)
    key = (mesh.devices.shape, accumulation)
    if key not in _compiled:
        _compiled[key] = compile_train_step(mesh, state, model=model, loss_fn=loss_function(TRIPLET, 2),
                                            optimizer=optimizer, paths=paths)
    losses = []
    for batch in images:
        state, metrics = _compiled[key](state, global_batch(mesh, {"images": batch}))
        losses.append(float(metrics["loss"]))
    return state, losses


def _assert_same(a, b, atol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=0)


@pytest.fixture(scope="module")
def one_device(setup):
    return _train(*setup, make_mesh(1, jax.devices()[:1]))  # 3 micro-batches: one update, one accumulated


@pytest.mark.slow
def test_eight_devices_give_the_one_device_parameters(setup, one_device):
    assert jax.device_count() == 8
    mesh = make_mesh(1)
    state, losses = _train(*setup, mesh)
    assert state.variables["lora"]["aggregator"]["frame_blocks_0"]["attn"]["qkv"]["lora_B"].sharding.mesh.size == 8
    assert np.isfinite(losses).all() and int(state.skipped) == 0 == int(one_device[0].skipped)
    np.testing.assert_allclose(losses, one_device[1], atol=1e-5)
    _assert_same(state.variables, one_device[0].variables, 2e-6)
    # The adapters moved from their zero start, so the comparison is not vacuous.
    lora_b = one_device[0].variables["lora"]["aggregator"]["global_blocks_0"]["mlp"]["fc2"]["lora_B"]
    assert float(jnp.abs(lora_b).max()) > 1e-4


@pytest.mark.slow
def test_parameter_sharding_over_a_model_axis_gives_the_same_parameters(setup, one_device):
    mesh = make_mesh(2)  # 4 copies of the batch split, each parameter split over 2 devices
    state, _ = _train(*setup, mesh)
    kernel = state.variables["params"]["geo_salad_head"]
    assert any("model" in str(leaf.sharding.spec) for leaf in jax.tree.leaves(kernel))
    _assert_same(state.variables, one_device[0].variables, 2e-6)


def test_frozen_variables_do_not_move(setup, one_device):
    model, variables, _ = setup
    trained = one_device[0].variables
    _assert_same(trained["params"]["aggregator"], variables["params"]["aggregator"], 0)
    dust_bin = (trained["params"]["geo_salad_head"]["dust_bin"], variables["params"]["geo_salad_head"]["dust_bin"])
    assert not np.allclose(*dust_bin)


def test_non_finite_micro_batch_is_not_applied(setup):
    model, variables, images = setup
    bad = images.copy()
    bad[1, 0, 0, 0, 0, 0, 0] = np.nan
    mesh = make_mesh(1, jax.devices()[:1])
    state, losses = _train(model, variables, bad[:2], mesh)
    clean, _ = _train(model, variables, images[:1], mesh)
    assert np.isnan(losses[1]) and int(state.bad_streak) == 1 and int(state.skipped) == 1
    assert int(state.step) == 2 and int(state.opt_state.mini_step) == 1  # the bad one was not accumulated
    _assert_same(state.variables, clean.variables, 0)
    _assert_same(state.opt_state, clean.opt_state, 0)


def test_accumulation_applies_one_update_every_k(setup, one_device):
    model, variables, images = setup
    mesh = make_mesh(1, jax.devices()[:1])
    half, _ = _train(model, variables, images[:1], mesh)
    _assert_same(half.variables, variables, 0)  # nothing applied after one micro-batch of two
    assert int(half.opt_state.gradient_step) == 0
    assert int(one_device[0].opt_state.gradient_step) == 1 and int(one_device[0].opt_state.mini_step) == 1
