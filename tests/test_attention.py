"""Blockwise attention against XLA's: values and gradients, with and without masks, over several blocks with
padding; CPU's default; no (tokens, tokens) score matrix in the compiled program; the TPU splash kernel in Pallas's
interpreter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unipr3d_jax import attention
from unipr3d_jax.attention import blockwise_attention, dot_product_attention, splash_attention


@pytest.fixture
def every_size_blockwise(monkeypatch):
    monkeypatch.setattr(attention, "BLOCKWISE_MIN_SCORES", 0)  # small test inputs take the blocked path too


def _qkv(batch, tokens, heads, dim, seed=0):
    rng = np.random.default_rng(seed)
    return [jnp.asarray(rng.normal(size=(batch, tokens, heads, dim)), jnp.float32) for _ in range(3)]


def _masks(batch, heads, tokens, seed=0):
    rng = np.random.default_rng(seed)
    keys = rng.uniform(size=(batch, 1, 1, tokens)) > 0.4
    keys[..., 0] = True
    full = rng.uniform(size=(batch, heads, tokens, tokens)) > 0.5
    return {"none": None, "keys": jnp.asarray(keys), "full": jnp.asarray(full)}


def _relative(a, b) -> float:
    return float(jnp.abs(a - b).max() / jnp.abs(b).max())


@pytest.mark.parametrize("mask_kind", ["none", "keys", "full"])
def test_blockwise_equals_xla_values_and_gradients(every_size_blockwise, mask_kind):
    q, k, v = _qkv(2, 45, 3, 16)  # 45 tokens: query blocks of 12 (4 blocks, 3 padded rows), key blocks of 9
    mask = _masks(2, 3, 45)[mask_kind]

    def xla(q, k, v):
        return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="xla")

    def blocked(q, k, v):
        return blockwise_attention(q, k, v, mask, query_block=12, key_block=9)

    assert _relative(blocked(q, k, v), xla(q, k, v)) < 1e-6
    loss = {name: jax.grad(lambda *x, f=f: jnp.sum(jnp.sin(f(*x)) * jnp.arange(16.0)), argnums=(0, 1, 2))
            for name, f in (("xla", xla), ("blocked", blocked))}
    for ours, theirs in zip(loss["blocked"](q, k, v), loss["xla"](q, k, v)):
        assert _relative(ours, theirs) < 1e-6


def test_padding_keys_get_no_weight_and_a_single_block_matches(every_size_blockwise):
    q, k, v = _qkv(1, 10, 2, 8, seed=1)
    expected = jax.nn.dot_product_attention(q, k, v, implementation="xla")
    # one block; 3 x 4 queries and 4 x 3 keys (2 of each padding); two even key blocks of 5
    for query_block, key_block in ((10, 10), (4, 3), (10, 7)):
        assert _relative(blockwise_attention(q, k, v, query_block=query_block, key_block=key_block), expected) < 1e-6


def test_cpu_default_is_blockwise_and_holds_no_token_by_token_matrix():
    tokens, heads = 10410, 16  # a global block of a 10-frame VGGT-1B sequence (compiled, never run)
    shapes = [jax.ShapeDtypeStruct((1, tokens, heads, 64), jnp.float32)] * 3
    compiled = {name: jax.jit(lambda q, k, v, name=name: dot_product_attention(q, k, v, implementation=name))
                .lower(*shapes).compile() for name in (None, "blockwise", "xla")}
    temp = {name: c.memory_analysis().temp_size_in_bytes for name, c in compiled.items()}
    one_head_scores = tokens * tokens * 4
    assert temp["xla"] >= heads * one_head_scores  # XLA's attention holds every head's scores at once
    # Head-major copies of q, k, v and the output, and blocks of at most 2048 x 2048 scores of one head.
    assert temp[None] == temp["blockwise"] < one_head_scores / 2


def test_splash_attention_in_pallas_interpret_mode_equals_xla():
    q, k, v = _qkv(2, 200, 2, 64, seed=3)  # 200 tokens: padded to two tiles of 128
    keys = np.ones((2, 1, 1, 200), bool)
    keys[1, ..., 150:] = False  # the second sequence's last frames are padding
    for mask in (None, jnp.asarray(keys)):
        expected = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="xla")
        assert _relative(splash_attention(q, k, v, mask, interpret=True), expected) < 1e-6
    with pytest.raises(ValueError, match="key masks"):
        splash_attention(q, k, v, _masks(2, 2, 200)["full"], interpret=True)
