"""Transformer building blocks shared by the DINOv2 encoder and the VGGT aggregator."""

from __future__ import annotations

import functools

import flax.linen as nn
import jax.numpy as jnp

from unipr3d_jax.attention import dot_product_attention, rope_2d
from unipr3d_jax.lora import LoRADense, LoRASettings

# PyTorch's LayerNorm computes the variance in two passes; Flax's fast variance (E[x^2] - E[x]^2) differs in float32.
LayerNorm = functools.partial(nn.LayerNorm, use_fast_variance=False)


class LayerScale(nn.Module):
    init_value: float = 1.0

    @nn.compact
    def __call__(self, x):
        gamma = self.param("gamma", nn.initializers.constant(self.init_value), (x.shape[-1],))
        return x * gamma


class Mlp(nn.Module):
    hidden_dim: int
    lora: LoRASettings | None = None
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, deterministic: bool = True):
        width = x.shape[-1]
        x = LoRADense(self.hidden_dim, self.lora, self.dtype, name="fc1")(x, deterministic)
        x = nn.gelu(x, approximate=False)  # the reference uses the exact erf GELU
        return LoRADense(width, self.lora, self.dtype, name="fc2")(x, deterministic)


class Attention(nn.Module):
    """Multi-head self-attention; optionally LayerNorm on q and k, then 2D RoPE (the VGGT aggregator's order)."""

    num_heads: int
    qk_norm: bool = False
    qk_norm_eps: float = 1e-5
    rope_frequency: float = 100.0
    implementation: str | None = None
    lora: LoRASettings | None = None
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, positions=None, mask=None, deterministic: bool = True):
        batch, tokens, width = x.shape
        head_dim = width // self.num_heads
        qkv = LoRADense(3 * width, self.lora, self.dtype, name="qkv")(x, deterministic)
        qkv = qkv.reshape(batch, tokens, 3, self.num_heads, head_dim)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        if self.qk_norm:
            q = LayerNorm(epsilon=self.qk_norm_eps, name="q_norm")(q)
            k = LayerNorm(epsilon=self.qk_norm_eps, name="k_norm")(k)
        if positions is not None:
            q = rope_2d(q, positions, self.rope_frequency)
            k = rope_2d(k, positions, self.rope_frequency)
        q, k, v = (t.astype(self.dtype) for t in (q, k, v))
        out = dot_product_attention(q, k, v, mask=mask, implementation=self.implementation)
        return LoRADense(width, self.lora, self.dtype, name="proj")(out.reshape(batch, tokens, width), deterministic)


class Block(nn.Module):
    """Pre-norm transformer block: x + ls1(attn(norm1 x)), then x + ls2(mlp(norm2 x))."""

    num_heads: int
    mlp_dim: int
    norm_eps: float
    qk_norm: bool = False
    rope_frequency: float = 100.0
    layer_scale_init: float = 1.0
    implementation: str | None = None
    lora: LoRASettings | None = None
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, positions=None, mask=None, deterministic: bool = True):
        attn = Attention(self.num_heads, qk_norm=self.qk_norm, rope_frequency=self.rope_frequency,
                         implementation=self.implementation, lora=self.lora, dtype=self.dtype, name="attn")
        h = attn(LayerNorm(epsilon=self.norm_eps, name="norm1")(x), positions, mask, deterministic)
        x = x + LayerScale(self.layer_scale_init, name="ls1")(h)
        h = Mlp(self.mlp_dim, self.lora, self.dtype, name="mlp")(LayerNorm(epsilon=self.norm_eps, name="norm2")(x),
                                                      deterministic)
        return x + LayerScale(self.layer_scale_init, name="ls2")(h)
