"""Exact nearest-neighbour search over descriptor databases of any size, and Recall@k as the field computes it.

`search` streams the database in chunks and keeps a running top-K per query, so memory is bounded by the chunk, not
the database; the database can live in a memory-mapped file (float32 or float16). `resident_search` holds the
database on the devices, split into one shard each, for databases that fit their memory together: every device ranks
its own shard and the per-device lists are gathered and merged. Distances are squared L2 in float32; ties go to the
lower database index, as a stable sort would order them.
"""

from __future__ import annotations

import functools
import mmap
import os
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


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


def _squared_distances(queries, rows):
    rows = rows.astype(jnp.float32)
    return jnp.sum(queries ** 2, axis=1, keepdims=True) - 2.0 * queries @ rows.T + jnp.sum(rows ** 2, axis=1)[None, :]


def _index_dtype():
    return jnp.int64 if jax.config.jax_enable_x64 else jnp.int32


@functools.partial(jax.jit, static_argnames="k")
def _merge_chunk(queries, chunk, offset, best_distances, best_indices, k: int):
    distances = _squared_distances(queries, chunk)
    indices = offset + jnp.arange(chunk.shape[0], dtype=_index_dtype())
    # Earlier candidates first: lax.top_k keeps the lower position among equal values, i.e. the lower index.
    all_distances = jnp.concatenate([best_distances, distances], axis=1)
    all_indices = jnp.concatenate([best_indices, jnp.broadcast_to(indices, distances.shape)], axis=1)
    negated, position = jax.lax.top_k(-all_distances, k)
    return -negated, jnp.take_along_axis(all_indices, position, axis=1)


def check_finite_rows(descriptors, what: str, chunk_size: int = 65536) -> None:
    """Raises naming how many rows (and the first ones) hold NaN or infinite values: such a row would silently drop
    out of every ranking, or rank nothing. Reads a memory-mapped array chunk by chunk."""
    bad = []
    for start, rows in _chunks(descriptors, chunk_size):
        bad += (start + np.flatnonzero(~np.isfinite(rows).all(axis=1))).tolist()
    if bad:
        raise ValueError(f"{what}: {len(bad)} of {len(descriptors)} descriptors hold NaN or infinite values "
                         f"(rows {bad[:10]}{' ...' if len(bad) > 10 else ''})")


def _checked_queries(queries, database, k: int) -> np.ndarray:
    queries = np.asarray(queries, np.float32)
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if len(database) < k:
        raise ValueError(f"k={k} is larger than the database ({len(database)} descriptors)")
    if queries.shape[1] != database.shape[1]:
        raise ValueError(f"query dimension {queries.shape[1]} differs from the database's {database.shape[1]}")
    return queries


def search(queries, database, k: int, chunk_size: int = 65536, devices: Sequence | None = None):
    """(distances, indices), each (queries, k), nearest first: exact squared-L2 top-k of every query.

    `database` is any (N, D) array-like (numpy, a memory map, float16 or float32); it is read chunk by chunk.
    Queries are split over `devices` (default: all local devices), each device holding every chunk.
    """
    queries = _checked_queries(queries, database, k)
    devices = list(devices) if devices is not None else jax.local_devices()
    pad = (-len(queries)) % len(devices)
    mesh = Mesh(np.asarray(devices), ("queries",))
    by_query = NamedSharding(mesh, PartitionSpec("queries"))
    q = jax.device_put(np.pad(queries, ((0, pad), (0, 0))), by_query)
    best_d = jax.device_put(np.full((len(q), k), np.inf, np.float32), by_query)
    best_i = jax.device_put(np.full((len(q), k), -1, np.int32), by_query)
    replicated = NamedSharding(mesh, PartitionSpec())
    for start, rows in _chunks(database, chunk_size):
        previous = best_d
        best_d, best_i = _merge_chunk(q, jax.device_put(rows, replicated), start, best_d, best_i, k)
        previous.block_until_ready()  # at most two chunks in flight: asynchronous dispatch would queue them all
    return np.asarray(best_d)[:len(queries)], np.asarray(best_i)[:len(queries)].astype(np.int64)


def resident_search(queries, database, k: int, devices: Sequence | None = None, query_block: int = 1024):
    """The same result as `search`, with the database resident on `devices` (default: all local devices) in equal
    row shards (the last padded), queries `query_block` at a time.

    Each device takes the top k of its shard (ties to the lower position), the lists are gathered in device order
    and merged by one more top k, which keeps the earlier device among equal distances: ties go to the lower index.
    A float16 database stays float16 on the devices; each shard is widened to float32 as it is searched.
    """
    queries = _checked_queries(queries, database, k)
    num_database, dim = database.shape
    devices = list(devices) if devices is not None else jax.local_devices()
    mesh = Mesh(np.asarray(devices), ("database",))
    shard_rows = max(-(-num_database // len(devices)), k)
    by_rows = NamedSharding(mesh, PartitionSpec("database"))

    def rows_of(index):
        start, stop = index[0].indices(shard_rows * len(devices))[:2]
        rows = np.asarray(database[min(start, num_database):min(stop, num_database)])
        return np.concatenate([rows, np.zeros((stop - start - len(rows), dim), rows.dtype)])

    shards = jax.make_array_from_callback((shard_rows * len(devices), dim), by_rows, rows_of)
    ranked = _resident_top_k(mesh, shard_rows, num_database, k)
    block = min(query_block, len(queries))
    distances, indices = [], []
    for start in range(0, len(queries), block):
        q = queries[start:start + block]
        d, i = ranked(jax.device_put(np.pad(q, ((0, block - len(q)), (0, 0))), NamedSharding(mesh, PartitionSpec())),
                      shards)
        distances.append(np.asarray(d)[:len(q)])
        indices.append(np.asarray(i)[:len(q)])
    return np.concatenate(distances), np.concatenate(indices).astype(np.int64)


@functools.lru_cache(maxsize=8)
def _resident_top_k(mesh, shard_rows: int, num_database: int, k: int):
    def per_device(queries, shard):
        offset = jax.lax.axis_index("database") * shard_rows
        indices = offset + jnp.arange(shard_rows, dtype=_index_dtype())
        distances = jnp.where(indices < num_database, _squared_distances(queries, shard), jnp.inf)
        negated, position = jax.lax.top_k(-distances, k)
        gathered = [jax.lax.all_gather(x, "database", axis=1, tiled=True) for x in (negated, indices[position])]
        negated, position = jax.lax.top_k(gathered[0], k)
        return -negated, jnp.take_along_axis(gathered[1], position, axis=1)

    return jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=(PartitionSpec(), PartitionSpec("database")),
                                 out_specs=(PartitionSpec(), PartitionSpec()), check_vma=False))


def _chunks(database, chunk_size: int):
    """(start, rows) over the database. A memory-mapped file is read with plain reads instead of through the
    mapping, so the pages already searched do not accumulate in the process's memory."""
    # Only a whole mapping: a slice of a memmap keeps its parent's `offset`, which would misplace the reads.
    if isinstance(database, np.memmap) and isinstance(database.base, mmap.mmap) and database.flags.c_contiguous:
        row_bytes = database.dtype.itemsize * database.shape[1]
        with open(database.filename, "rb") as f:
            for start in range(0, len(database), chunk_size):
                count = min(chunk_size, len(database) - start)
                f.seek(database.offset + start * row_bytes)
                rows = np.fromfile(f, database.dtype, count * database.shape[1]).reshape(count, -1)
                yield start, rows
        return
    for start in range(0, len(database), chunk_size):
        yield start, np.asarray(database[start:start + chunk_size])


def brute_force_search(queries, database, k: int):
    """The reference for tests and small sets: float64 distances, stable argsort."""
    queries, database = np.asarray(queries, np.float64), np.asarray(database, np.float64)
    distances = ((queries[:, None, :] - database[None]) ** 2).sum(-1)
    order = np.argsort(distances, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(distances, order, axis=1), order


STORE_DTYPES = (np.dtype(np.float32), np.dtype(np.float16))


class DescriptorStore:
    """Descriptors appended batch by batch into a memory-mapped `.npy` file of known final size."""

    def __init__(self, path: str | os.PathLike, count: int, dim: int, dtype=np.float32):
        if np.dtype(dtype) not in STORE_DTYPES:
            raise ValueError(f"{path}: descriptors are stored as float32 or float16, not {np.dtype(dtype)} (an "
                             "integer type would round every value to 0)")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.array = np.lib.format.open_memmap(self.path, mode="w+", dtype=np.dtype(dtype), shape=(count, dim))
        self.filled = 0

    def append(self, rows: np.ndarray) -> None:
        end = self.filled + len(rows)
        if end > len(self.array):
            raise ValueError(f"{self.path}: {end} rows exceed the declared {len(self.array)}")
        self.array[self.filled:end] = rows
        self.filled = end

    def close(self) -> np.ndarray:
        """Flushes and returns a read-only memory map of the finished file."""
        if self.filled != len(self.array):
            raise ValueError(f"{self.path}: {self.filled} of {len(self.array)} rows written")
        self.array.flush()
        del self.array
        return np.load(self.path, mmap_mode="r")
