"""Recall@k as the field computes it."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def recall_at_k(predictions: np.ndarray, positives: Sequence[np.ndarray], ks=(1, 5, 10)) -> dict[int, float]:
    """Fraction of queries with a true positive among their first k predictions, for each k; a query without
    positives counts as a miss (readers drop such queries where the protocol does)."""
    predictions = np.asarray(predictions)
    if len(predictions) != len(positives):
        raise ValueError(f"{len(predictions)} prediction rows for {len(positives)} queries")
    if max(ks) > predictions.shape[1]:
        raise ValueError(f"k={max(ks)} needs at least {max(ks)} predictions per query, got {predictions.shape[1]}")
    first_hit = np.full(len(predictions), np.inf)
    for q, (row, truth) in enumerate(zip(predictions, positives)):
        hits = np.flatnonzero(np.isin(row, truth))
        if hits.size:
            first_hit[q] = hits[0]
    return {k: float(np.mean(first_hit < k)) for k in ks}
