"""Cached hard-negative mining (the MSLS toolkit's option): descriptors of all training queries and of a random
pool of database sequences, computed with the current parameters on every device (`unipr3d_jax.inference`), then
each query's negatives are its nearest pool sequences outside its negative radius."""

from __future__ import annotations

import numpy as np

from unipr3d_jax.data.pipelines import LoadFrames
from unipr3d_jax.data.pipelines import mine_hard_negatives as nearest_outside_radius
from unipr3d_jax.inference import Describer


def mine_negatives(model, variables, mesh, train_set, size_hw, num_negatives: int, pool_size: int,
                   batch_size: int, seed: int, epoch: int) -> np.ndarray:
    """(queries, num_negatives) database indices for this epoch's tuples."""
    places = train_set.places
    rng = np.random.default_rng([seed, epoch, 17])
    pool = np.sort(rng.choice(len(places.database), min(pool_size, len(places.database)), replace=False))
    describe = Describer(model, variables, mesh, batch_size)
    load = LoadFrames(places.root, tuple(size_hw))
    queries = describe(places.queries, load, desc=f"mining: queries (epoch {epoch})")
    candidates = describe([places.database[i] for i in pool], load, desc=f"mining: pool (epoch {epoch})")
    return nearest_outside_radius(train_set, queries, pool, candidates, num_negatives)
