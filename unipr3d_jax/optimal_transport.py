"""SALAD-style optimal transport of tokens to clusters: a log-domain Sinkhorn with a dustbin, and GeM pooling.

Plain float32 `jnp` functions (the heads call them under any compute dtype), differentiable, iterations static.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def log_sinkhorn(log_a, log_b, scores, num_iters: int, reg: float = 1.0):
    """Entropic transport plan in the log domain for (batch, rows, cols) `scores`.

    `log_a` (batch, rows) and `log_b` (batch, cols) are the log marginals. Each iteration updates the row
    potentials u and then the column potentials v, so the columns of the result are normalised exactly and the
    rows approximately. Returns scores/reg + u + v.
    """
    scores = scores.astype(jnp.float32) / reg
    log_a, log_b = log_a.astype(jnp.float32), log_b.astype(jnp.float32)

    def step(carry, _):
        _, v = carry
        u = log_a - jax.nn.logsumexp(scores + v[:, None, :], axis=2)
        v = log_b - jax.nn.logsumexp(scores + u[:, :, None], axis=1)
        return (u, v), None

    (u, v), _ = jax.lax.scan(step, (jnp.zeros_like(log_a), jnp.zeros_like(log_b)), None, length=num_iters)
    return scores + u[:, :, None] + v[:, None, :]


def dustbin_marginals(num_clusters: int, num_tokens: int):
    """Log marginals of SALAD's problem: every cluster and token -log(n + m); the dustbin row also gets log(n - m)."""
    if num_tokens <= num_clusters:
        raise ValueError(f"optimal transport needs more tokens than clusters (the dustbin's mass is log(n - m)); "
                         f"got {num_tokens} tokens for {num_clusters} clusters")
    norm = -math.log(num_tokens + num_clusters)
    log_a = jnp.full((num_clusters + 1,), norm, jnp.float32).at[-1].add(math.log(num_tokens - num_clusters))
    return log_a, jnp.full((num_tokens,), norm, jnp.float32)


def matching_log_probs(scores, dustbin_score, num_iters: int = 3, reg: float = 1.0):
    """Log assignment of n tokens to m clusters plus a dustbin row, for (batch, m, n) scores.

    The dustbin row holds one learned score; the result is shifted by log(n + m) so that each column sums to 1.
    """
    batch, num_clusters, num_tokens = scores.shape
    log_a, log_b = dustbin_marginals(num_clusters, num_tokens)
    dustbin = jnp.broadcast_to(jnp.asarray(dustbin_score, jnp.float32), (batch, 1, num_tokens))
    augmented = jnp.concatenate([scores.astype(jnp.float32), dustbin], axis=1)
    log_p = log_sinkhorn(jnp.broadcast_to(log_a, (batch, num_clusters + 1)), jnp.broadcast_to(log_b, (batch, num_tokens)),
                         augmented, num_iters, reg)
    return log_p + math.log(num_tokens + num_clusters)


def gem(x, p, eps: float = 1e-6, axis=-2):
    """Generalised mean over `axis`: mean(clip(x, eps)^p)^(1/p)."""
    return jnp.mean(jnp.clip(x, eps) ** p, axis=axis) ** (1.0 / p)


def l2_normalize(x, axis=-1, eps: float = 1e-12):
    """x / max(||x||, eps), as torch.nn.functional.normalize."""
    return x / jnp.maximum(jnp.linalg.norm(x, axis=axis, keepdims=True), eps)
