"""Exact nearest-neighbour search over descriptor databases of any size.

`search` streams the database in chunks and keeps a running top-K per query, so memory is bounded by the chunk (and,
with JAX, a block of queries), not by the database or the number of queries; the database can live in a
memory-mapped file (float32 or float16). It runs on JAX or, where installed, on faiss (`search_backend`).
`resident_search` holds the database on the devices, split into one shard each, for databases that fit their memory
together: every device ranks its own shard and the per-device lists are gathered and merged. Distances are squared
L2 in float32; ties go to the lower database index, as a stable sort would order them.
"""

from __future__ import annotations

import functools
import importlib.util
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from unipr3d_jax.cli import first_line
from unipr3d_jax.retrieval.memory import check_resident_fit, device_rows_dtype, resident_too_big
from unipr3d_jax.retrieval.store import read_chunks

# Float32 distances of one query block to one chunk, with one working copy: the search's memory beyond the chunk.
DISTANCE_BUDGET_BYTES = 32 * 2**20  # 64 queries per 65,536-row chunk: the fastest block measured on CPU
SEARCH_BACKENDS = ("auto", "jax", "faiss")


def _squared_distances(queries, rows):
    rows = rows.astype(jnp.float32)
    return jnp.sum(queries ** 2, axis=1, keepdims=True) - 2.0 * queries @ rows.T + jnp.sum(rows ** 2, axis=1)[None, :]


def _index_dtype():
    return jnp.int64 if jax.config.jax_enable_x64 else jnp.int32


def _merge_top_k(distances, indices, k: int):
    """The k smallest of each row; among equal distances the earlier column, so candidates must come in index
    order (lax.top_k keeps the lower position among equal values)."""
    negated, position = jax.lax.top_k(-distances, k)
    return -negated, jnp.take_along_axis(indices, position, axis=1)


@functools.partial(jax.jit, static_argnames="k")
def _merge_chunk(query_blocks, chunk, offset, best_distances, best_indices, k: int):
    """Folds one database chunk into the running top k of every query block, one block at a time (lax.map), so
    the distance buffer is block x chunk whatever the number of queries. The chunk's own top k comes first, then
    its merge with the running list (earlier chunks first: the lower index among equal distances)."""
    rows = chunk.astype(jnp.float32)  # once per chunk, not per block
    indices = offset + jnp.arange(chunk.shape[0], dtype=_index_dtype())
    keep = min(k, chunk.shape[0])

    def merge_block(block):
        queries, best_d, best_i = block
        distances = _squared_distances(queries, rows)
        chunk_d, chunk_i = _merge_top_k(distances, jnp.broadcast_to(indices, distances.shape), keep)
        return _merge_top_k(jnp.concatenate([best_d, chunk_d], 1), jnp.concatenate([best_i, chunk_i], 1), k)

    return jax.lax.map(merge_block, (query_blocks, best_distances, best_indices))


def _checked_queries(queries, database, k: int) -> np.ndarray:
    queries = np.asarray(queries, np.float32)
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if len(database) < k:
        raise ValueError(f"k={k} is larger than the database ({len(database)} descriptors)")
    if queries.shape[1] != database.shape[1]:
        raise ValueError(f"query dimension {queries.shape[1]} differs from the database's {database.shape[1]}")
    return queries


def query_block_for(chunk_size: int, budget_bytes: int = DISTANCE_BUDGET_BYTES) -> int:
    """Queries per block such that a block's float32 distances to one chunk, and one working copy, fit the
    budget."""
    return max(1, budget_bytes // (8 * chunk_size))


def search_backend(backend: str = "auto") -> str:
    """"jax" or "faiss" for a requested backend: "auto" is faiss where it is installed and JAX runs on the CPU (it
    is faster there), else JAX (accelerators, TPUs). Asking for faiss without it installed is an error."""
    if backend not in SEARCH_BACKENDS:
        raise ValueError(f"search backend must be one of {SEARCH_BACKENDS}, got {backend!r}")
    if backend == "jax" or (backend == "auto" and jax.default_backend() != "cpu"):
        return "jax"
    if importlib.util.find_spec("faiss") is None:
        if backend == "faiss":
            raise ValueError("search backend 'faiss' needs the faiss package: pip install 'unipr3d-jax[faiss]' "
                             "(faiss-cpu), or faiss-gpu")
        return "jax"
    return "faiss"


def search(queries, database, k: int, chunk_size: int = 65536, devices: Sequence | None = None,
           query_block: int | None = None, backend: str = "auto"):
    """(distances, indices), each (queries, k), nearest first: exact squared-L2 top-k of every query.

    `database` is any (N, D) array-like (numpy, a memory map, float16 or float32); it is read chunk by chunk.
    `backend` (see `search_backend`): with JAX, queries are split over `devices` (default: all local devices),
    each device holding every chunk, and go through each chunk `query_block` per device at a time (default:
    `query_block_for(chunk_size)`), so memory is bounded by the chunk and the block, not by the number of queries.
    With faiss, each chunk is searched by `faiss.knn` (its own query blocks and threads).
    """
    queries = _checked_queries(queries, database, k)
    if search_backend(backend) == "faiss":
        if devices is not None or query_block is not None:
            raise ValueError("devices and query_block apply to the JAX search backend, not faiss")
        return _faiss_search(queries, database, k, chunk_size)
    devices = list(devices) if devices is not None else jax.local_devices()
    if query_block is not None and (not isinstance(query_block, (int, np.integer)) or query_block < 1):
        raise ValueError(f"query_block must be a positive integer, got {query_block!r}")
    per_device = -(-len(queries) // len(devices))
    block = min(query_block or query_block_for(chunk_size), per_device)
    num_blocks = -(-per_device // block)
    # Block b holds rows [b * width, (b + 1) * width) of the padded queries, split over the devices.
    width = block * len(devices)
    padded = np.pad(queries, ((0, num_blocks * width - len(queries)), (0, 0)))
    mesh = Mesh(np.asarray(devices), ("queries",))
    by_query = NamedSharding(mesh, PartitionSpec(None, "queries"))
    q = jax.device_put(padded.reshape(num_blocks, width, -1), by_query)
    best_d = jax.device_put(np.full((num_blocks, width, k), np.inf, np.float32), by_query)
    best_i = jax.device_put(np.full((num_blocks, width, k), -1, np.int32), by_query)
    replicated = NamedSharding(mesh, PartitionSpec())
    placed = device_rows_dtype(database.dtype, devices)
    for start, rows in read_chunks(database, chunk_size):
        previous = best_d
        best_d, best_i = _merge_chunk(q, jax.device_put(rows.astype(placed, copy=False), replicated), start, best_d,
                                      best_i, k)
        previous.block_until_ready()  # at most two chunks in flight: asynchronous dispatch would queue them all
    distances = np.asarray(best_d).reshape(-1, k)[:len(queries)]
    return distances, np.asarray(best_i).reshape(-1, k)[:len(queries)].astype(np.int64)


def _faiss_search(queries, database, k: int, chunk_size: int):
    """faiss's exact L2 search chunk by chunk, merged as the JAX search merges (ties to the lower index; faiss
    orders equal distances within a chunk by its heap, so each chunk's list is re-sorted by distance, then index)."""
    import faiss

    knn = functools.partial(faiss.knn_gpu, faiss.StandardGpuResources()) if faiss.get_num_gpus() else faiss.knn
    best_d = np.full((len(queries), 0), np.inf, np.float32)
    best_i = np.full((len(queries), 0), -1, np.int64)
    for start, rows in read_chunks(database, chunk_size):
        chunk_d, chunk_i = knn(queries, np.ascontiguousarray(rows, np.float32), min(k, len(rows)))
        all_d, all_i = np.concatenate([best_d, chunk_d], 1), np.concatenate([best_i, start + chunk_i], 1)
        order = np.lexsort((all_i, all_d), axis=1)[:, :k]
        best_d, best_i = np.take_along_axis(all_d, order, 1), np.take_along_axis(all_i, order, 1)
    return best_d, best_i


def resident_search(queries, database, k: int, devices: Sequence | None = None, query_block: int = 1024):
    """The same result as `search`, with the database resident on `devices` (default: all local devices) in equal
    row shards (the last padded), queries `query_block` at a time.

    Each device takes the top k of its shard (ties to the lower position), the lists are gathered in device order
    and merged by one more top k, which keeps the earlier device among equal distances: ties go to the lower index.
    A float16 database stays float16 on accelerators (`device_rows_dtype`); each shard is widened to float32 as it
    is searched.
    """
    queries = _checked_queries(queries, database, k)
    num_database, dim = database.shape
    devices = list(devices) if devices is not None else jax.local_devices()
    mesh = Mesh(np.asarray(devices), ("database",))
    shard_rows = max(-(-num_database // len(devices)), k)
    placed = device_rows_dtype(database.dtype, devices)
    check_resident_fit(shard_rows * dim * placed.itemsize, devices, database.shape)
    by_rows = NamedSharding(mesh, PartitionSpec("database"))

    def rows_of(index):
        start, stop = index[0].indices(shard_rows * len(devices))[:2]
        rows = np.asarray(database[min(start, num_database):min(stop, num_database)], placed)
        return np.concatenate([rows, np.zeros((stop - start - len(rows), dim), placed)])

    block = min(query_block, len(queries))
    try:
        shards = jax.make_array_from_callback((shard_rows * len(devices), dim), by_rows, rows_of)
        ranked = _resident_top_k(mesh, shard_rows, num_database, k)
        distances, indices = [], []
        for start in range(0, len(queries), block):
            q = queries[start:start + block]
            d, i = ranked(jax.device_put(np.pad(q, ((0, block - len(q)), (0, 0))),
                                         NamedSharding(mesh, PartitionSpec())), shards)
            distances.append(np.asarray(d)[:len(q)])
            indices.append(np.asarray(i)[:len(q)])
    except (MemoryError, jax.errors.JaxRuntimeError) as error:
        if not isinstance(error, MemoryError) and "RESOURCE_EXHAUSTED" not in str(error):
            raise
        raise resident_too_big(shard_rows * dim * placed.itemsize, devices, database.shape,
                               f"and the devices ran out of memory holding it and searching {block} queries at a "
                               f"time ({first_line(error)})") from None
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


def brute_force_search(queries, database, k: int):
    """The reference for tests and small sets: float64 distances, stable argsort."""
    queries, database = np.asarray(queries, np.float64), np.asarray(database, np.float64)
    distances = ((queries[:, None, :] - database[None]) ** 2).sum(-1)
    order = np.argsort(distances, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(distances, order, axis=1), order


