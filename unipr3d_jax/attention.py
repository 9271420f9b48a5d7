"""Scaled dot-product attention and 2D rotary position embedding, as plain functions."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def dot_product_attention(q, k, v, mask=None, implementation: str | None = None):
    """Attention with scale 1/sqrt(head_dim).

    q, k, v are (batch, tokens, heads, head_dim): the layout `jax.nn.dot_product_attention` expects. A
    (batch, heads, tokens, head_dim) array passed here would attend across heads without any error, so the
    rank and the head axis are checked. `mask` is boolean, broadcastable to (batch, heads, q_tokens, k_tokens),
    True where attention is allowed. `implementation` is None (JAX chooses), "xla" or "cudnn".
    """
    if q.ndim != 4 or k.shape != v.shape or q.shape[0] != k.shape[0] or q.shape[2:] != k.shape[2:]:
        raise ValueError(f"attention expects q, k, v as (batch, tokens, heads, head_dim) with matching batch, heads "
                         f"and head_dim; got q {q.shape}, k {k.shape}, v {v.shape}")
    return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=implementation)


def rope_2d(x, positions, frequency: float = 100.0):
    """Rotate x (batch, tokens, heads, head_dim) by 2D integer positions (..., tokens, 2) given as (row, col).

    The first half of each head is rotated by the row, the second half by the column. Within each half of
    size d, channel i is paired with channel i + d/2 ("rotate half") and turns at frequency^(-2j/d), j < d/2.
    Position (0, 0) leaves a token unchanged.
    """
    head_dim = x.shape[-1]
    if head_dim % 4:
        raise ValueError(f"rope_2d needs head_dim divisible by 4, got {head_dim}")
    half = head_dim // 2
    rows, cols = x[..., :half], x[..., half:]
    return jnp.concatenate([_rope_1d(rows, positions[..., 0], frequency),
                            _rope_1d(cols, positions[..., 1], frequency)], axis=-1)


def _rope_1d(x, positions, frequency):
    dim = x.shape[-1]
    inv_freq = 1.0 / (frequency ** (jnp.arange(0, dim, 2, dtype=jnp.float32) / dim))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq
    angles = jnp.concatenate([angles, angles], axis=-1).astype(x.dtype)
    cos, sin = jnp.cos(angles)[..., None, :], jnp.sin(angles)[..., None, :]  # broadcast over heads
    first, second = x[..., : dim // 2], x[..., dim // 2:]
    rotated = jnp.concatenate([-second, first], axis=-1)
    return x * cos + rotated * sin


def patch_positions(grid_h: int, grid_w: int, num_special: int):
    """RoPE positions (tokens, 2) for one frame: special tokens at (0, 0), patch (r, c) at (r + 1, c + 1)."""
    rows, cols = jnp.meshgrid(jnp.arange(grid_h), jnp.arange(grid_w), indexing="ij")
    patches = jnp.stack([rows.reshape(-1), cols.reshape(-1)], axis=-1) + 1
    return jnp.concatenate([jnp.zeros((num_special, 2), patches.dtype), patches], axis=0)
