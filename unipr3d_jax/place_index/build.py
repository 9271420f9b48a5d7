"""`place_index build`: describe a folder or video into an index, appending to what the last build left, one build
at a time per index, each a transaction (`pending`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from unipr3d_jax.folder_lock import FolderLock
from unipr3d_jax.place_index.descriptors import describe, model_identity
from unipr3d_jax.place_index.frames import list_frames, make_items
from unipr3d_jax.place_index.pending import (PendingBuild, committed_earlier, pending_build, remove_other_counts,
                                             resumable)
from unipr3d_jax.place_index.positions import item_position, positions_of
from unipr3d_jax.place_index.storage import INDEX_FILE, IndexPart, read_parts, remove_stale, write_meta, write_part
from unipr3d_jax.retrieval.approximate import ApproximateIndex, IndexSettings
from unipr3d_jax.retrieval.projection import Projection, ProjectionSettings, load_projection
from unipr3d_jax.retrieval.sharded import DatabaseShard, shard_projection, together

BUILD_LOCK = "build.lock"  # held by the build running on the index


def build(args) -> int:
    """One build at a time per index (a second is refused naming the first; process 0 holds the lock for all):
    each appends to what the last left."""
    import jax

    lock = FolderLock(args.index, BUILD_LOCK, "a running place index build",
                      "wait for it to finish, then build again to append")
    try:
        together(lambda: lock.acquire() if jax.process_index() == 0 else None, jax.process_count() > 1)
        return _build(args)
    finally:
        lock.release()


def _projection(index: Path, old: dict | None, args) -> tuple[Projection | None, int]:
    """(the projection the build's descriptors come out with, or the dimension to fit one to on this build's
    descriptors: 0 for full descriptors). An index keeps the projection of its first build."""
    asked = args.projection or args.projection_dim
    if old is not None:
        if asked:
            raise ValueError(f"{index}: an index keeps the projection of its first build; omit --projection and "
                             "--projection-dim to append, or build a new index")
        return (load_projection(index / old["projection"]) if old.get("projection") else None), 0
    if args.projection and args.projection_dim:
        raise ValueError("--projection: a fitted projection has its own dimension; give it or --projection-dim")
    return (load_projection(args.projection) if args.projection else None), args.projection_dim


def _approximate_settings(parts: list[IndexPart] | None, args) -> IndexSettings:
    """The approximate index asked for (--index-kind and its parameters), or the one the index has."""
    if args.index_kind is None:
        if parts is not None and parts[0].approximate is not None:
            return ApproximateIndex.load(parts[0].approximate).settings
        return IndexSettings()
    settings = IndexSettings(kind=args.index_kind, nlist=args.nlist, pq_m=args.pq_m, pq_bits=args.pq_bits,
                             hnsw_m=args.hnsw_m)
    problems = settings.problems()
    if problems:
        raise ValueError("index settings: " + "; ".join(problems))
    return settings


def _identity(index: Path, old: dict | None, model, variables, projection, fit_dim: int, args) -> dict:
    """What an index's descriptors are comparable by; an append must match the index's."""
    identity = {"model": model_identity(model, variables), "checkpoint": str(args.checkpoint),
                "descriptor_dim": fit_dim or (projection.dim if projection else model.config.descriptor_dim),
                "sequence_length": args.sequence_length, "size": list(args.image_size)}
    if old is not None:
        clash = {k: (old["identity"][k], identity[k]) for k in ("model", "descriptor_dim", "sequence_length", "size")
                 if old["identity"][k] != identity[k]}
        if clash:
            raise ValueError(f"{index} was built with other settings {clash} (stored, requested); use a new index")
    return identity


def _build(args) -> int:
    import jax

    from unipr3d_jax import load_unipr3d

    process, processes = jax.process_index(), jax.process_count()
    split, lead = processes > 1, process == 0
    model, variables = load_unipr3d(args.checkpoint, attention_implementation=args.attention)
    index = args.index
    old, old_parts = read_parts(index) if (index / INDEX_FILE).is_file() else (None, None)
    if old is not None and len(old_parts) != processes:
        raise ValueError(f"{index}: built by {len(old_parts)} process(es); append to it with as many (this build "
                         f"runs on {processes})")
    projection, fit_dim = _projection(index, old, args)
    approximate = _approximate_settings(old_parts, args)
    identity = _identity(index, old, model, variables, projection, fit_dim, args)
    if lead:
        remove_other_counts(index, processes)
    # Process 0 writes a video's frames; the others go on once they are there.
    frames = together(lambda: list_frames(args.images, index / "frames", args.video_stride, write=lead), split)
    positions = positions_of(frames, args.positions)
    items = make_items(frames, args.sequence_length)
    generation = 0 if old is None else old.get("generation", 0) + 1
    pending = pending_build(index, {"identity": identity, "projection_from": str(args.projection or ""),
                                    "appends_to": None if old is None else generation - 1}, items, process,
                            processes)
    committed = committed_earlier(pending, old, len(items), split)
    if committed is not None:  # the last build was stopped after its commit: finish its clean-up
        pending.remove()
        if committed == "same":
            if lead:
                print(f"{index}: these {len(items)} items were added by the build stopped after it wrote "
                      f"{INDEX_FILE}; nothing added ({len(old['entries'])} items)")
            return 0
    pending = resumable(pending, len(items))
    described, stats = describe(model, variables, items, args.image_size, args.batch_size, pending.progress,
                                projection, split, args.stall_timeout)
    shard = described if split else DatabaseShard.whole(described)
    if fit_dim:
        projection = shard_projection(ProjectionSettings(dim=fit_dim, whiten=args.whiten, normalize=True), shard)
        shard = dataclasses.replace(shard, rows=projection(shard.rows))
    entries = [{"item": item, "position": item_position(item, positions)} for item in items]
    rows, numbers = np.asarray(shard.rows, np.float32), shard.indices
    if old is not None:
        own = old_parts[process]
        rows = np.concatenate([own.descriptors, rows])
        numbers = np.concatenate([own.items, numbers + len(old["entries"])])
        entries = old["entries"] + entries
    _commit(index, pending, generation, identity, entries, rows, numbers, approximate, projection)
    if lead:
        resumed = f", {stats['resumed']} of them described by an interrupted build" if stats["resumed"] else ""
        searched = "" if approximate.kind == "exact" else f", {approximate.kind} index"
        over = f" in {processes} parts" if split else ""
        print(f"{index}: {len(entries)} items ({len(items)} added{resumed}), descriptors "
              f"({len(entries)}, {rows.shape[1]}){over}{searched}")
    return 0


def _commit(index: Path, pending: PendingBuild, generation: int, identity: dict, entries: list, rows: np.ndarray,
            numbers: np.ndarray, approximate: IndexSettings, projection: Projection | None) -> None:
    """Every process's part of the new generation, then index.json naming it and the build (the commit: process
    0's atomic rename), then the pending files and the older generation's files removed."""
    import jax

    process, processes = jax.process_index(), jax.process_count()
    split = processes > 1
    together(lambda: write_part(index, generation, rows, numbers, approximate, process, processes), split)
    together(lambda: write_meta(index, identity, entries, generation, processes, approximate, projection,
                                pending.name) if process == 0 else None, split)
    pending.remove()
    if process == 0:
        remove_stale(index)
