"""Cached hard-negative mining (the MSLS toolkit's option): descriptors of all training queries and of a random
pool of database sequences, computed with the current parameters and split over every device, then each query's
negatives are its nearest pool sequences outside its negative radius."""

from __future__ import annotations

import jax
import numpy as np
from jax.experimental import multihost_utils
from tqdm import tqdm

from unipr3d_jax.data.pipelines import LoadFrames, pad_batch
from unipr3d_jax.evaluation import jitted_apply
from unipr3d_jax.data.pipelines import mine_hard_negatives as nearest_outside_radius
from unipr3d_jax.training.step import global_batch


def describe(model, variables, mesh, root, items, size_hw, batch_size: int, desc: str) -> np.ndarray:
    """Descriptors (len(items), D) in order; each global batch is split over the data axis and every process
    loads only its rows."""
    load = LoadFrames(root, tuple(size_hw))
    forward = jitted_apply(model)
    processes, index = jax.process_count(), jax.process_index()
    if batch_size % processes:
        raise ValueError(f"mining.batch_size={batch_size} must be divisible by the {processes} processes")
    local = batch_size // processes
    rows = []
    for start in tqdm(range(0, len(items), batch_size), desc=desc, unit="batch", disable=index != 0):
        mine = items[start + index * local:start + (index + 1) * local]
        # A process with no rows left in the last batch still takes part, with a padding-only batch.
        batch = pad_batch([{"images": load(paths)} for paths in mine] or [{"images": load(items[0])}], local)
        if not mine:
            batch["valid"][:] = False
        out = forward(variables, global_batch(mesh, {"images": batch["images"]})["images"])
        valid = global_batch(mesh, {"valid": batch["valid"]})["valid"]
        out, valid = (multihost_utils.process_allgather(a, tiled=True) for a in (out, valid))
        rows.append(np.asarray(out)[np.asarray(valid)])
    return np.concatenate(rows)


def mine_negatives(model, variables, mesh, train_set, size_hw, num_negatives: int, pool_size: int,
                   batch_size: int, seed: int, epoch: int) -> np.ndarray:
    """(queries, num_negatives) database indices for this epoch's tuples."""
    places = train_set.places
    rng = np.random.default_rng([seed, epoch, 17])
    pool = np.sort(rng.choice(len(places.database), min(pool_size, len(places.database)), replace=False))
    queries = describe(model, variables, mesh, places.root, list(places.queries), size_hw, batch_size,
                       f"mining: queries (epoch {epoch})")
    candidates = describe(model, variables, mesh, places.root, [places.database[i] for i in pool], size_hw,
                          batch_size, f"mining: pool (epoch {epoch})")
    return nearest_outside_radius(train_set, queries, pool, candidates, num_negatives)
