"""`place_index query`: the nearest index entries of each query image or window, printed (and drawn)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from unipr3d_jax.match_grids import write_match_grid
from unipr3d_jax.place_index.descriptors import describe, model_identity
from unipr3d_jax.place_index.frames import list_frames, make_items
from unipr3d_jax.place_index.positions import item_position, positions_of
from unipr3d_jax.place_index.storage import IndexPart, read_parts
from unipr3d_jax.retrieval import search
from unipr3d_jax.retrieval.approximate import IVF_KINDS, ApproximateIndex
from unipr3d_jax.retrieval.projection import load_projection
from unipr3d_jax.retrieval.sharded import DatabaseShard, merge_lists, search_shards, together

# The query flags that tune one kind of approximate index each.
SEARCH_FLAGS = {"nprobe": IVF_KINDS, "ef_search": ("hnsw",)}


def _searchers(parts: list[IndexPart], args) -> list:
    """A search function per part: exact, or through its approximate index with the flags that apply to it (a
    flag for another kind of index is refused naming the index's kind)."""
    loaded = [None if p.approximate is None else ApproximateIndex.load(p.approximate) for p in parts]
    kind = "exact" if loaded[0] is None else loaded[0].settings.kind
    has = "no approximate index (exact search)" if kind == "exact" else f"an approximate index of kind {kind}"
    for flag, kinds in SEARCH_FLAGS.items():
        if getattr(args, flag) is not None and kind not in kinds:
            raise ValueError(f"--{flag.replace('_', '-')}: {args.index} has {has}; the flag tunes "
                             f"{'/'.join(kinds)} indexes only")
    return [search if index is None else
            (lambda queries, rows, k, index=index: index.search(queries, k, nprobe=args.nprobe,
                                                                ef_search=args.ef_search))
            for index in loaded]


def _own_parts(parts: list[IndexPart], args) -> list[int]:
    """The parts this process searches: its own with several processes (as many as built the index), else all."""
    import jax

    if jax.process_count() == 1:
        return list(range(len(parts)))
    if jax.process_count() != len(parts):
        raise ValueError(f"{args.index}: built by {len(parts)} processes; query it with as many, or with one "
                         f"(this query runs on {jax.process_count()})")
    return [jax.process_index()]


def _search_parts(descriptors: np.ndarray, parts: list[IndexPart], own: list[int], searchers: list, total: int,
                  k: int):
    """(distances, entry numbers) of the k nearest entries: with several processes each searches its own part and
    the lists are merged over processes; one process searches every part and merges them itself."""
    import jax

    split = jax.process_count() > 1
    found = [search_shards(descriptors, DatabaseShard(parts[p].descriptors, parts[p].items, total, split), k, searcher)
             for p, searcher in zip(own, searchers)]
    if len(found) == 1:
        return found[0]
    return merge_lists(np.stack([d for d, _ in found]), np.stack([i for _, i in found]), k)


def query(args) -> int:
    import jax

    from unipr3d_jax import load_unipr3d

    lead = jax.process_index() == 0
    index = args.index
    meta, parts = read_parts(index)
    own = _own_parts(parts, args)
    searchers = together(lambda: _searchers([parts[p] for p in own], args), jax.process_count() > 1)
    identity = meta["identity"]
    model, variables = load_unipr3d(args.checkpoint or identity["checkpoint"], attention_implementation=args.attention)
    if model_identity(model, variables) != identity["model"]:
        raise ValueError(f"{index} was built by another model; query it with the same checkpoint")
    frames = together(lambda: list_frames(args.images, (args.visualize or index) / "query_frames",
                                          args.video_stride, write=lead), jax.process_count() > 1)
    items = make_items(frames, identity["sequence_length"])
    projection = load_projection(index / meta["projection"]) if meta.get("projection") else None
    descriptors, _ = describe(model, variables, items, identity["size"], args.batch_size, projection=projection,
                              stall_timeout=args.stall_timeout)
    total = len(meta["entries"])
    distances, neighbours = _search_parts(descriptors, parts, own, searchers, total, min(args.top_k, total))
    if not lead:
        return 0
    positions = positions_of(frames, args.positions)
    for q, item in enumerate(items):
        print(f"{item[0]}:")
        here = item_position(item, positions)
        for rank, (j, d) in enumerate(zip(neighbours[q], distances[q]), start=1):
            entry = meta["entries"][j]
            metres = ""
            if here is not None and entry["position"] is not None:
                metres = f"  {math.dist(here, entry['position']):.1f} m away"
            print(f"  {rank}. {entry['item'][0]}  distance {math.sqrt(max(d, 0.0)):.4f}{metres}")
        if args.visualize:
            matches = [meta["entries"][j] for j in neighbours[q]]
            correct = [None if here is None or m["position"] is None else math.dist(here, m["position"]) <= args.radius
                       for m in matches]
            write_match_grid(args.visualize / f"{Path(item[0]).stem}_matches.jpg", item[0],
                             [m["item"][0] for m in matches], correct)
    return 0
