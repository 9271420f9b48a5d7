"""The descriptor heads against the UniPR-3D PyTorch fixtures (tests/fixtures/unipr3d_heads.*)."""

import jax
import numpy as np
import pytest
from flax import traverse_util
from safetensors.numpy import load_file

from unipr3d_jax.config import HeadConfig
from unipr3d_jax.heads import SaladHead, TokenPooling

BOUND = 2e-5
SIZES = HeadConfig(hidden_dim=56, token_hidden_dim=80, token_mid_dim=24, token_post_hidden_dim=40, token_dim=32,
                   num_clusters=8, cluster_dim=16)


@pytest.fixture(scope="module")
def golden(fixtures_dir):
    return load_file(fixtures_dir / "unipr3d_heads.safetensors")


def torch_to_flax(golden, prefix):
    """Reference head parameters to a Flax tree: Linear and 1x1-conv weights become (in, out) kernels."""
    flat = {}
    for key, value in golden.items():
        if not key.startswith(prefix):
            continue
        *path, leaf = key[len(prefix):].split(".")
        if leaf == "weight":
            value, leaf = value.reshape(value.shape[:2]).T, "kernel"
        flat[tuple(path) + (leaf,)] = value
    return {"params": traverse_util.unflatten_dict(flat)}


def test_token_pooling(golden):
    pool = TokenPooling(hidden_dim=80, mid_dim=24, post_hidden_dim=40, out_dim=32)
    out = jax.jit(pool.apply)(torch_to_flax(golden, "tokenpool.param."), golden["tokenpool.input"])
    np.testing.assert_allclose(out, golden["tokenpool.output"], atol=BOUND, rtol=0)
    assert np.allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-6)


def test_dino_head_with_gradient(golden):
    head = SaladHead(SIZES, use_first_token=True)
    variables = torch_to_flax(golden, "headA.param.")
    tokens = golden["headA.input_tokens"]
    out = jax.jit(head.apply)(variables, tokens)
    np.testing.assert_allclose(out, golden["headA.output"], atol=BOUND, rtol=0)
    grad = jax.jit(jax.grad(lambda t: (head.apply(variables, t) * golden["headA.grad_weights"]).sum()))(tokens)
    np.testing.assert_allclose(grad, golden["headA.grad_input_tokens"], atol=BOUND, rtol=0)
    ot = out[:, :128].reshape(2, 16, 8)
    np.testing.assert_allclose(np.linalg.norm(ot, axis=1), 1.0, atol=1e-6)  # every cluster block is unit norm


def test_geo_head(golden):
    head = SaladHead(SIZES, use_first_token=False)
    out = jax.jit(head.apply)(torch_to_flax(golden, "headB.param."), golden["headB.input_tokens"])
    np.testing.assert_allclose(out, golden["headB.output"], atol=BOUND, rtol=0)


def test_dino_head_ignores_frame_order_and_geo_head_ignores_first_token(golden):
    tokens = golden["headA.input_tokens"]
    head = SaladHead(SIZES, use_first_token=True)
    variables = torch_to_flax(golden, "headA.param.")
    permuted = tokens[:, [2, 0, 1]]
    dino = jax.jit(head.apply)
    np.testing.assert_allclose(dino(variables, permuted), dino(variables, tokens), atol=1e-5)
    geo = SaladHead(SIZES, use_first_token=False)
    geo_vars = torch_to_flax(golden, "headB.param.")
    geo_tokens = golden["headB.input_tokens"].copy()
    geo_apply = jax.jit(geo.apply)
    before = geo_apply(geo_vars, geo_tokens)
    geo_tokens[:, :, 0] += 100.0  # the camera token is discarded
    np.testing.assert_array_equal(geo_apply(geo_vars, geo_tokens), before)
