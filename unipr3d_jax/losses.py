"""Training losses of the released recipes, in float32.

Multi-frame (MSLS): an in-batch semi-hard triplet loss on raw descriptors. Single-frame (GSV-Cities): the
multi-similarity miner and loss on cosine similarities, as pytorch-metric-learning computes them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from unipr3d_jax.optimal_transport import l2_normalize


def _euclidean(a, b):
    """Pairwise L2 distances (..., n, D) x (..., m, D) -> (..., n, m), from differences (exact for small sets).
    The gradient at a zero distance is 0, as torch.cdist's, rather than NaN."""
    squared = jnp.sum(jnp.square(a[..., :, None, :] - b[..., None, :, :]), axis=-1)
    zero = squared == 0  # not `> 0`, which would turn NaN into a zero distance
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, squared)))


def semi_hard_triplet_loss(descriptors, num_positives: int = 2, margin: float = 0.1):
    """Descriptors (B, 1 + nPos + nNeg, D), laid out [query, positives, negatives], to the batch-mean hinge.

    Per query: d_ap is the distance to the farthest positive; d_an is the nearest negative strictly inside
    (d_ap, d_ap + margin), or the nearest negative overall if none is. Returns (loss, per-query details).
    """
    if descriptors.ndim != 3 or descriptors.shape[1] < num_positives + 2:
        raise ValueError(f"descriptors must be (batch, 1 + {num_positives} positives + negatives, dim), "
                         f"got shape {descriptors.shape}")
    x = descriptors.astype(jnp.float32)
    query = x[:, :1]
    d_pos = _euclidean(query, x[:, 1:1 + num_positives])[:, 0]
    d_neg = _euclidean(query, x[:, 1 + num_positives:])[:, 0]
    d_ap = jnp.max(d_pos, axis=1)
    semi_hard = (d_neg > d_ap[:, None]) & (d_neg < d_ap[:, None] + margin)
    found = jnp.any(semi_hard, axis=1)
    d_an = jnp.where(found, jnp.min(jnp.where(semi_hard, d_neg, jnp.inf), axis=1), jnp.min(d_neg, axis=1))
    per_query = jax.nn.relu(d_ap - d_an + margin)
    return jnp.mean(per_query), {"per_query": per_query, "d_ap": d_ap, "d_an": d_an, "semi_hard_found": found,
                                 "dist_pos": d_pos, "dist_neg": d_neg}


def cosine_similarity_matrix(embeddings):
    x = l2_normalize(embeddings.astype(jnp.float32))
    return x @ x.T


def pair_masks(labels):
    """(positive, negative) boolean (N, N) masks of all pairs; self-pairs are neither."""
    same = labels[:, None] == labels[None, :]
    return same & ~jnp.eye(labels.shape[0], dtype=bool), ~same


def multi_similarity_mine(embeddings, labels, epsilon: float = 0.1):
    """The multi-similarity miner on cosine similarity: keeps positive (i, p) when S_ip - eps < max_n S_in and
    negative (i, n) when S_in + eps > min_p S_ip. Returns (positive, negative) (N, N) masks; no gradient."""
    similarity = jax.lax.stop_gradient(cosine_similarity_matrix(embeddings))
    positive, negative = pair_masks(labels)
    hardest_negative = jnp.max(jnp.where(negative, similarity, -jnp.inf), axis=1, keepdims=True)
    easiest_positive = jnp.min(jnp.where(positive, similarity, jnp.inf), axis=1, keepdims=True)
    return positive & (similarity - epsilon < hardest_negative), negative & (similarity + epsilon > easiest_positive)


def _log1p_sum_exp(x, mask):
    """log(1 + sum over the mask of exp(x)) per row, 0 for a row with an empty mask."""
    with_one = jnp.concatenate([jnp.where(mask, x, -jnp.inf), jnp.zeros((x.shape[0], 1), x.dtype)], axis=1)
    return jax.nn.logsumexp(with_one, axis=1)


def multi_similarity_loss(embeddings, labels, alpha: float = 1.0, beta: float = 50.0, base: float = 0.0,
                          masks=None):
    """Multi-similarity loss on cosine similarity, averaged over all anchors (anchors without pairs count 0).

    `masks` = (positive, negative) pairs to use, e.g. from `multi_similarity_mine`; None uses all pairs."""
    similarity = cosine_similarity_matrix(embeddings)
    positive, negative = pair_masks(labels) if masks is None else masks
    pos_term = _log1p_sum_exp(-alpha * (similarity - base), positive) / alpha
    neg_term = _log1p_sum_exp(beta * (similarity - base), negative) / beta
    return jnp.mean(pos_term + neg_term)


def mined_multi_similarity_loss(embeddings, labels, epsilon: float = 0.1, alpha: float = 1.0, beta: float = 50.0,
                                base: float = 0.0):
    """The single-frame recipe: mine, then the loss over the mined pairs. Returns (loss, details), where
    `batch_acc` is the fraction of anchors without any mined positive (the reference's logged accuracy)."""
    masks = multi_similarity_mine(embeddings, labels, epsilon)
    loss = multi_similarity_loss(embeddings, labels, alpha, beta, base, masks)
    return loss, {"batch_acc": 1.0 - jnp.mean(jnp.any(masks[0], axis=1)),
                  "mined_positive_pairs": jnp.sum(masks[0]), "mined_negative_pairs": jnp.sum(masks[1])}
