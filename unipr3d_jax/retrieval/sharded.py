"""A database split over processes: each process keeps the rows its own devices described, in its own store,
searches them for every query, and the per-process top-k lists are merged into the global top-k.

The merged list equals one process's search over the whole database: the global top k is among the union of the
per-process top k, and ties go to the lower global index (within a process its rows are in global order, across
processes the merge sorts by distance, then index). Only (queries x k) distances and indices travel between
processes, never database rows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from unipr3d_jax.retrieval.projection import Moments, Projection, ProjectionSettings, moments_of
from unipr3d_jax.locations import location
from unipr3d_jax.retrieval.store import read_chunks

# Global indices travel as int32 (JAX's default integer): room for 2**31 - 1 database rows.
_NO_ROW = np.iinfo(np.int32).max


@dataclasses.dataclass(frozen=True)
class DatabaseShard:
    """This process's database rows (an (n, D) array-like, e.g. a memory-mapped store), the global index of each
    (increasing), and the number of rows over all processes; `split`: the other processes hold the other rows, and
    searches and checks run on all of them together."""

    rows: object
    indices: np.ndarray
    total: int
    split: bool = False

    @classmethod
    def whole(cls, database) -> "DatabaseShard":
        """The whole database held by one process."""
        return cls(database, np.arange(len(database)), len(database))

    @property
    def dim(self) -> int:
        return int(np.shape(self.rows)[1])


def shard_store_path(path: str | Path, process: int, count: int) -> Path:
    """`<stem>.process-<i>-of-<n>.npy` beside a store path `<stem>.npy`: one file per process."""
    path = location(path, "store")
    return path.with_name(f"{path.stem}.process-{process}-of-{count}{path.suffix}")


def owned_items(num_items: int, batch_size: int, rows: slice) -> np.ndarray:
    """The items of a pass that land on a process holding `rows` of every batch of `batch_size` (batches start at
    0, batch_size, ...; the last one's padding rows are no items), in order."""
    starts = np.arange(0, num_items, batch_size)
    items = (starts[:, None] + np.arange(rows.start, rows.stop)[None, :]).ravel()
    return items[items < num_items]


def _gathered(local: np.ndarray) -> np.ndarray:
    """(processes, ...) of every process's `local` (one process: just it), bit for bit."""
    local = np.ascontiguousarray(local)
    if jax.process_count() == 1:
        return local[None]
    from jax.experimental import multihost_utils

    gathered = np.asarray(multihost_utils.process_allgather(_as_words(local)))
    return _from_words(gathered, local, (len(gathered), *local.shape))


def _as_words(local: np.ndarray) -> np.ndarray:
    """64-bit values as pairs of 32-bit words, which JAX (without x64) sends unchanged instead of rounding them."""
    return local.view(np.uint32) if local.dtype.itemsize == 8 else local


def _from_words(sent: np.ndarray, like: np.ndarray, shape) -> np.ndarray:
    return sent.view(like.dtype).reshape(shape) if like.dtype.itemsize == 8 else sent


def from_process_zero(rows: np.ndarray | None, shape, dtype=np.float32) -> np.ndarray:
    """Process 0's `rows` on every process (the others pass None)."""
    from jax.experimental import multihost_utils

    local = np.ascontiguousarray(rows if jax.process_index() == 0 else np.zeros(shape), dtype)
    return _from_words(np.asarray(multihost_utils.broadcast_one_to_all(_as_words(local))), local, local.shape)


def shard_projection(settings: ProjectionSettings, shard: DatabaseShard) -> Projection | None:
    """The projection `settings` ask for, on every process: fitted by process 0 (on the moments of the whole
    database, combined from every process's part, or on the `fit` file) or read there, and sent to the others, so
    every process projects with the same one."""
    if not settings.enabled:
        return None
    lead = jax.process_index() == 0
    sample = shard_moments(shard) if settings.fits_database else shard.rows
    fitted = together(lambda: settings.projection(sample) if lead or not shard.split else None, shard.split)
    return _projection_from_process_zero(fitted) if shard.split else fitted


def _projection_from_process_zero(projection: Projection | None) -> Projection:
    lead = jax.process_index() == 0
    dim, input_dim = (int(n) for n in from_process_zero(
        np.array(projection.components.shape) if lead else None, (2,), np.int32))
    arrays = [from_process_zero(getattr(projection, name) if lead else None, shape, dtype)
              for name, shape, dtype in (("mean", (input_dim,), np.float32),
                                         ("components", (dim, input_dim), np.float32),
                                         ("variances", (dim,), np.float64))]
    flags = from_process_zero(np.array([projection.whiten, projection.normalize, projection.samples]) if lead
                              else None, (3,), np.int32)
    return Projection(*arrays, whiten=bool(flags[0]), normalize=bool(flags[1]), samples=int(flags[2]))


def shard_moments(shard: DatabaseShard, chunk_size: int = 4096) -> Moments:
    """The moments of the whole database on every process: each process's rows streamed, then, with a split
    database, the processes' moments combined (count-weighted mean; scatter = the parts' scatters plus each part's
    count times the outer product of its mean's deviation), the scatter gathered a block of rows at a time."""
    local = together(lambda: moments_of(shard.rows, chunk_size), shard.split)
    if not shard.split:
        return local
    counts = _gathered(np.array([local.count], np.int32)).ravel().astype(np.float64)
    means = _gathered(local.mean)
    merged = Moments(shard.dim)
    merged.count = int(counts.sum())
    merged.mean = (counts[:, None] * means).sum(axis=0) / max(merged.count, 1)
    deviations = means - merged.mean
    block = max(1, (256 << 20) // (8 * shard.dim * len(counts)))
    for start in range(0, shard.dim, block):
        rows = slice(start, start + block)
        merged.scatter[rows] = (_gathered(local.scatter[rows]).sum(axis=0)
                                + np.einsum("p,pi,pj->ij", counts, deviations[:, rows], deviations))
    return merged


def together(work: Callable, split: bool):
    """`work()` on this process; with a split database, a failure (ValueError, OSError) on any process raises on
    every process, each failed one its own error, so none waits for the others at the next collective."""
    try:
        result, error = work(), None
    except (ValueError, OSError) as raised:
        result, error = None, raised
    failed = _gathered(np.array([error is not None], np.int32)).ravel() if split else np.array([error is not None])
    if error is not None:
        raise error
    if failed.any():
        raise ValueError(f"process {int(np.flatnonzero(failed)[0])} failed in its part of the database (its own "
                         "error says why)")
    return result


def check_finite_shard(shard: DatabaseShard, what: str, chunk_size: int = 65536) -> None:
    """Raises on every process, naming how many rows over all processes (and the first ones) hold NaN or infinite
    values: such a row would silently drop out of every ranking, or rank nothing."""
    bad = [shard.indices[start + np.flatnonzero(~np.isfinite(rows).all(axis=1))]
           for start, rows in read_chunks(shard.rows, chunk_size)]
    bad = np.concatenate(bad) if bad else np.zeros(0, np.int64)
    gathered = _gathered if shard.split else (lambda local: local[None])
    counts = gathered(np.array([len(bad)], np.int32)).ravel()
    firsts = gathered(np.pad(bad[:10], (0, 10 - len(bad[:10])), constant_values=-1).astype(np.int32))
    if counts.sum():
        rows = np.sort(firsts[firsts >= 0])[:10].tolist()
        raise ValueError(f"{what}: {int(counts.sum())} of {shard.total} descriptors hold NaN or infinite values "
                         f"(rows {rows}{' ...' if counts.sum() > 10 else ''})")


def merge_lists(distances: np.ndarray, indices: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest of (lists, queries, m) candidate lists, per query: by distance, then lower index."""
    distances = np.concatenate(list(distances), axis=1)
    indices = np.concatenate(list(indices), axis=1).astype(np.int64)
    order = np.lexsort((indices, distances), axis=1)[:, :k]
    return np.take_along_axis(distances, order, 1), np.take_along_axis(indices, order, 1)


def search_shards(queries: np.ndarray, shard: DatabaseShard, k: int,
                  local_search: Callable) -> tuple[np.ndarray, np.ndarray]:
    """(distances, global indices), each (queries, k), on every process: `local_search(queries, rows, k)` (an
    exact or approximate search returning local positions) over this process's rows, merged over processes. Every
    process passes the same queries."""
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if k > shard.total:
        raise ValueError(f"k={k} is larger than the database ({shard.total} descriptors)")
    queries = np.asarray(queries, np.float32)
    distances = np.full((len(queries), k), np.inf, np.float32)
    indices = np.full((len(queries), k), _NO_ROW, np.int64)
    local_k = min(k, len(shard.indices))
    if local_k:
        found_d, found_i = together(lambda: local_search(queries, shard.rows, local_k), shard.split)
        distances[:, :local_k], indices[:, :local_k] = found_d, shard.indices[found_i]
    elif shard.split:
        together(lambda: None, True)  # the others' searches may fail
    if not shard.split:
        return distances, indices
    return merge_lists(_gathered(distances), _gathered(indices.astype(np.int32)), k)
