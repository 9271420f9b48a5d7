"""Describing places on every device: the one engine that evaluation, the place search, mining, validation during
training and the demo use.

An item is a tuple of frame keys (image paths relative to a root; the anchor frame first for sequences), and all
items of one pass have the same length. `Describer` turns items into descriptors, in their order:
- in global batches of one fixed size, the last padded, so a pass compiles once per (model, batch shape);
- each batch split over the mesh's data axis, every process loading only the frames of its own rows;
- frames shared by several items (the overlapping windows of sequence datasets and videos) through DINOv2 once:
  their outputs wait in a frame cache on the devices and every window containing them reads them from there, so
  only the aggregator and the heads run per window;
- the descriptors gathered to every process, or written by process 0 to a memory-mapped file as they come, or
  kept where they were described: each process writes its own rows to its own file (`retrieval.sharded`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import grain
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from tqdm import tqdm

from unipr3d_jax.backbone import encode_frames
from unipr3d_jax.data.pipelines import DEFAULT_READ_AHEAD, to_iterator
from unipr3d_jax.model import inference_form
from unipr3d_jax.pass_progress import PassProgress, agreed_start
from unipr3d_jax.retrieval import open_store
from unipr3d_jax.retrieval.projection import Projection
from unipr3d_jax.retrieval.sharded import DatabaseShard, owned_items, shard_store_path
from unipr3d_jax.sharding import (batch_sharding, data_axis_size, make_mesh, process_rows, put_on_mesh,
                                  replicated, traced_on)

# keys -> (len(keys), H, W, 3) uint8, or float32 in [0, 1], e.g. unipr3d_jax.data.pipelines.LoadFrames(root, size_hw)
FrameLoader = Callable[[Sequence[str]], np.ndarray]


@dataclasses.dataclass(frozen=True)
class Batch:
    """Items start, ..., start + count - 1 described together (the rest of the batch is padding)."""

    start: int
    count: int


@dataclasses.dataclass(frozen=True)
class CachedBatch(Batch):
    """A batch of windows read from the frame cache: first each chunk's frames are encoded into the cache slots
    beside them (padding goes to the spare last slot), then row i of the batch gathers the slots `rows[i]`."""

    chunks: tuple[tuple[tuple[str, ...], np.ndarray], ...]
    rows: np.ndarray  # (batch, length) cache slots

    @property
    def frames_encoded(self) -> int:
        return sum(len(keys) for keys, _ in self.chunks)


class FrameCache(NamedTuple):
    """DINOv2 outputs {"cls", "registers", "patches"} of the cached frames, one slot each, and their image size."""

    tokens: dict
    size_hw: tuple[int, int]


def shares_frames(items: Sequence[Sequence[str]]) -> bool:
    return len({key for item in items for key in item}) < sum(len(item) for item in items)


def plan_batches(num_items: int, batch_size: int) -> list[Batch]:
    return [Batch(start, min(batch_size, num_items - start)) for start in range(0, num_items, batch_size)]


def plan_frame_cache(items: Sequence[tuple[str, ...]], batch_size: int) -> list[CachedBatch]:
    """Batches of windows over a cache of batch_size * length slots (plus one spare for padding).

    A batch's frames that are not cached yet are encoded into the least recently used slots that this batch does
    not need; so when items come in traversal order (as the readers list them) every frame is encoded once."""
    length = len(items[0])
    capacity = batch_size * length
    slot_of: dict[str, int] = {}
    owner: list[str | None] = [None] * capacity
    last_used = np.full(capacity, -1)
    plan = []
    for step, start in enumerate(range(0, len(items), batch_size)):
        batch = items[start:start + batch_size]
        needed = list(dict.fromkeys(key for item in batch for key in item))
        for key in needed:
            if key in slot_of:
                last_used[slot_of[key]] = step
        new = [key for key in needed if key not in slot_of]
        free = [int(s) for s in np.argsort(last_used, kind="stable") if last_used[s] < step][:len(new)]
        for key, slot in zip(new, free):
            if owner[slot] is not None:
                del slot_of[owner[slot]]
            owner[slot], slot_of[key], last_used[slot] = key, slot, step
        chunks = tuple((tuple(keys), np.array([slot_of[k] for k in keys] + [capacity] * (batch_size - len(keys)),
                                              np.int32))
                       for keys in (new[c:c + batch_size] for c in range(0, len(new), batch_size)))
        rows = [[slot_of[key] for key in item] for item in batch]
        rows += [rows[0]] * (batch_size - len(batch))
        plan.append(CachedBatch(start, len(batch), chunks, np.array(rows, np.int32)))
    return plan


def _padded(keys: Sequence, size: int) -> list:
    """`keys` to `size` entries, repeating the last (padding rows still need an image of the right shape)."""
    return list(keys) + [keys[-1]] * (size - len(keys))


def load_batch(batch: Batch, items, load: FrameLoader, batch_size: int, rows: slice) -> dict:
    """This process's share of a batch: images (rows, L, H, W, 3) of its items, or, for a cached batch, the frames
    (rows, H, W, 3) of every chunk."""
    if isinstance(batch, CachedBatch):
        return {"chunks": [load(_padded(keys, batch_size)[rows]) for keys, _ in batch.chunks]}
    mine = _padded(items[batch.start:batch.start + batch.count], batch_size)[rows]
    return {"images": np.stack([load(item) for item in mine])}


def loaded_batches(plan: Sequence[Batch], items, load: FrameLoader, batch_size: int,
                   rows: slice = slice(None)) -> grain.MapDataset:
    """The plan's batches as `load_batch` gives them, as a grain dataset (read ahead by threads, or decoded by
    worker processes through `to_iterator(..., workers=N)`)."""
    return grain.MapDataset.source(list(plan)).map(functools.partial(load_batch, items=items, load=load,
                                                                     batch_size=batch_size, rows=rows))


@functools.lru_cache(maxsize=8)
def compiled_programs(model, mesh) -> dict:
    """The jitted steps of one model on one mesh, shared by every pass and caller:
    - forward(variables, images) -> descriptors;
    - empty_cache(variables, frames, capacity) -> room for the DINOv2 outputs of `capacity` frames like these and a
      spare slot that padding overwrites, replicated;
    - encode_into(variables, cache, frames, slots) -> the cache (donated) with the frames' outputs in those slots;
    - from_cache(variables, cache, rows, size_hw) -> descriptors of the windows whose frames sit in those slots."""
    by_batch, everywhere = batch_sharding(mesh), replicated(mesh)

    def encode_into(variables, cache, frames, slots):
        tokens = encode_frames(model.config.backbone, variables, frames)
        return jax.tree.map(lambda c, t: c.at[slots].set(t.astype(c.dtype)), cache, tokens)

    def from_cache(variables, cache, rows, size_hw):
        dino = {k: v[rows] for k, v in cache.items()}
        shape_only = jnp.zeros(rows.shape + tuple(size_hw) + (3,), jnp.float32)  # the backbone reads its shape
        return model.apply(variables, shape_only, dino=dino)

    def empty_cache(variables, frames, capacity):
        tokens = jax.eval_shape(lambda: encode_frames(model.config.backbone, variables, frames[:1]))
        return jax.tree.map(lambda t: jnp.zeros((capacity + 1,) + t.shape[1:], t.dtype), tokens)

    on_mesh = functools.partial(traced_on, mesh)
    return {"forward": jax.jit(on_mesh(model.apply), out_shardings=by_batch),
            "empty_cache": jax.jit(on_mesh(empty_cache), static_argnums=2, out_shardings=everywhere),
            "encode_into": jax.jit(on_mesh(encode_into), out_shardings=everywhere, donate_argnums=1),
            "from_cache": jax.jit(on_mesh(from_cache), static_argnums=3, out_shardings=by_batch)}


class Describer:
    """Descriptors (N, D) of items with one model, on every device of `mesh` (default: all devices, data axis).
    It runs the model in its `model.inference_form` (LoRA folded in, bfloat16 layers' weights stored cast).

    `batch_size` items run at a time, rounded up to a multiple of the data axis. The variables are laid out on the
    mesh (replicated, or split over its model axis). With `projection` (`retrieval.projection`), the descriptors
    come out projected. Batches are read `read_ahead` ahead (by `workers` processes, or threads when 0); one that
    takes longer than `stall_timeout` seconds (> 0) to read raises InputStalled naming `stall_setting`. `stats`
    describes the last pass.
    """

    def __init__(self, model, variables, mesh=None, batch_size: int = 8, workers: int = 0,
                 read_ahead: int = DEFAULT_READ_AHEAD, stall_timeout: float = 0, projection: Projection | None = None,
                 stall_setting: str = "config.stall_timeout"):
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        if projection is not None and projection.input_dim != model.config.descriptor_dim:
            raise ValueError(f"the projection takes {projection.input_dim}-dimensional descriptors; the model makes "
                             f"{model.config.descriptor_dim}")
        model, variables = inference_form(model, variables)
        self.model, self.workers, self.read_ahead, self.projection = model, workers, read_ahead, projection
        self.stall_timeout = stall_timeout
        self.stall_setting = stall_setting
        self.mesh = make_mesh() if mesh is None else mesh
        data = data_axis_size(self.mesh)
        self.batch_size = -(-batch_size // data) * data
        self.variables = put_on_mesh(self.mesh, variables)
        self.programs = compiled_programs(model, self.mesh)
        self.stats: dict = {}

    def __call__(self, items: Sequence[Sequence[str]], load: FrameLoader, *, desc: str = "describe",
                 store_path: str | Path | None = None, store_dtype=np.float32, reuse_frames: bool | None = None,
                 progress: PassProgress | None = None, split_store: bool = False) -> np.ndarray | DatabaseShard | None:
        """Descriptors of `items` in order. With `store_path` they go to a memory-mapped `.npy` file that process
        0 writes and returns (other processes return None); with `progress` too, the pass records each finished
        batch and continues where an earlier run of it stopped. With `split_store` too, every process writes only
        the rows its devices described, to its own file (`sharded.shard_store_path`; one process: `store_path`),
        and returns them as a `DatabaseShard`. `reuse_frames` (default: whenever items share frames) sends each
        frame through DINOv2 once."""
        items, length = _checked(items, desc)
        if (progress is not None or split_store) and store_path is None:
            raise ValueError(f"{desc}: a resumable or split pass needs a store_path")
        rows = process_rows(self.mesh, self.batch_size)
        split = split_store and jax.process_count() > 1
        if split:
            store_path = shard_store_path(store_path, jax.process_index(), jax.process_count())
            progress = None if progress is None else progress.at(store_path)
        resumed = agreed_start(progress, len(items), each_process=split)
        remaining = items[resumed:]  # whole batches were recorded, so the batches stay those of a full pass
        reuse_frames = shares_frames(items) if reuse_frames is None else reuse_frames
        plan = [] if not remaining else plan_frame_cache(remaining, self.batch_size) if reuse_frames else (
            plan_batches(len(remaining), self.batch_size))
        batches = to_iterator(loaded_batches(plan, remaining, load, self.batch_size, rows), workers=self.workers,
                              read_ahead=self.read_ahead, stall_timeout=self.stall_timeout,
                              setting=self.stall_setting) if plan else iter(())
        kept = (owned_items(len(items), self.batch_size, rows if self._owns(rows) else slice(0, 0)) if split else
                None)
        out = _Output(store_path, len(items), self.descriptor_dim, store_dtype, resumed, kept, progress)
        cache, start = None, time.perf_counter()
        with tqdm(total=len(items) * length, initial=resumed * length, desc=desc, unit="img",
                  disable=jax.process_index() != 0, leave=False) as bar:
            def collect(batch: Batch, descriptors: jax.Array) -> None:
                if split:  # this process's rows of the batch that are items (`kept` is sorted)
                    local = multihost_utils.global_array_to_host_local_array(descriptors, self.mesh,
                                                                              batch_sharding(self.mesh).spec)
                    first = resumed + batch.start
                    ours = np.searchsorted(kept, first + batch.count) - np.searchsorted(kept, first)
                    found = np.asarray(local)[:ours]
                else:
                    found = np.asarray(multihost_utils.process_allgather(descriptors, tiled=True))[:batch.count]
                out.append(found if self.projection is None else self.projection(found))
                if progress is not None:
                    out.record(progress, resumed + batch.start + batch.count)
                bar.update(batch.count * length)

            running = None  # a batch dispatched and not yet gathered: the devices work while its results travel
            for batch, loaded in zip(plan, batches):
                descriptors, cache = self._describe(batch, loaded, cache, length)
                if running is not None:
                    collect(*running)
                running = batch, descriptors
            if running is not None:
                collect(*running)
        seconds = time.perf_counter() - start
        described = len(remaining)
        self.stats = {"items": len(items), "resumed": resumed, "described": described, "frames": described * length,
                      "batches": len(plan),
                      "dino_frames": sum(b.frames_encoded for b in plan) if reuse_frames else described * length,
                      "batch_size": self.batch_size, "seconds": seconds,
                      "images_per_second": described * length / seconds if described else 0.0}
        return out.result()

    @property
    def descriptor_dim(self) -> int:
        return self.model.config.descriptor_dim if self.projection is None else self.projection.dim

    def _owns(self, rows: slice) -> bool:
        """Whether this process keeps the batch rows it holds: the first process holding them does (with a model
        axis over processes, several hold the same rows)."""
        held = multihost_utils.process_allgather(np.array([rows.start, rows.stop], np.int32))
        return not any((held[p] == held[jax.process_index()]).all() for p in range(jax.process_index()))

    def _describe(self, batch: Batch, loaded: dict, cache, length: int):
        """(descriptors of the batch as a global array, the frame cache after it)."""
        if not isinstance(batch, CachedBatch):
            return self.programs["forward"](self.variables, self._split(loaded["images"])), cache
        for (_, slots), frames in zip(batch.chunks, loaded["chunks"]):
            frames = self._split(frames)
            if cache is None:
                cache = FrameCache(self.programs["empty_cache"](self.variables, frames, self.batch_size * length),
                                   tuple(frames.shape[1:3]))
            tokens = self.programs["encode_into"](self.variables, cache.tokens, frames, self._split_whole(slots))
            cache = cache._replace(tokens=tokens)
        rows = self._split_whole(batch.rows)
        return self.programs["from_cache"](self.variables, cache.tokens, rows, cache.size_hw), cache

    def _split(self, local) -> jax.Array:
        """This process's rows of a batch as a global array split over the data axis."""
        return jax.make_array_from_process_local_data(batch_sharding(self.mesh), local)

    def _split_whole(self, array) -> jax.Array:
        """An array every process holds whole (plan bookkeeping) as a global array split over the data axis."""
        return self._split(np.asarray(array)[process_rows(self.mesh, len(array))])


def _checked(items, desc: str) -> tuple[list[tuple[str, ...]], int]:
    items = [tuple(item) for item in items]
    lengths = {len(item) for item in items}
    if not items or len(lengths) != 1 or 0 in lengths:
        raise ValueError(f"{desc}: needs one or more items of one non-zero length, got {len(items)} items of "
                         f"lengths {sorted(lengths)}")
    return items, lengths.pop()


class _Output:
    """Descriptor rows as they come: kept in host memory, or appended to a memory-mapped store by process 0 (after
    the `resumed` items an earlier run left there, as `progress` proved them), or, with `kept` (the items this
    process keeps), appended to this process's own store."""

    def __init__(self, store_path, count: int, dim: int, dtype, resumed: int = 0, kept: np.ndarray | None = None,
                 progress: PassProgress | None = None):
        self.in_memory, self.kept = store_path is None, kept
        self.rows: list[np.ndarray] = []
        self.store = None
        if store_path is not None and (kept is not None or jax.process_index() == 0):
            total, rows = (len(kept), int((kept < resumed).sum())) if kept is not None else (count, resumed)
            digest = None if progress is None else progress.digest_at(resumed, rows)
            self.store = open_store(store_path, total, dim, dtype, rows, digest)
        self.count = count

    def record(self, progress: PassProgress, done: int) -> None:
        """Flushes the store and records that it holds the pass's first `done` items, so a kill after this loses
        nothing before."""
        if self.store is not None:
            self.store.flush()
            progress.record(self.count, done, self.store.filled, self.store.digest)

    def append(self, rows: np.ndarray) -> None:
        if self.store is not None:
            self.store.append(rows)
        elif self.in_memory:
            self.rows.append(rows)

    def result(self) -> np.ndarray | DatabaseShard | None:
        if self.kept is not None:
            return DatabaseShard(self.store.close(), self.kept, self.count, split=True)
        if self.store is not None:
            return self.store.close()
        return np.concatenate(self.rows) if self.in_memory else None
