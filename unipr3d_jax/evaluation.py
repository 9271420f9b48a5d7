"""Recall@k evaluation of a model on an evaluation set (describe, search, score) and its reports.

Evaluation sets are named in `unipr3d_jax.data.registry`; descriptors come from `unipr3d_jax.inference`.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from unipr3d_jax.data.pipelines import LoadFrames
from unipr3d_jax.data.records import DatasetError, PlaceSet
from unipr3d_jax.inference import Describer
from unipr3d_jax.pass_progress import PassProgress
from unipr3d_jax.provenance import files_digest, items_digest
from unipr3d_jax.retrieval import recall_at_k
from unipr3d_jax.retrieval.projection import ProjectionSettings, project_rows, save_projection
from unipr3d_jax.retrieval.searcher import SearchSettings
from unipr3d_jax.retrieval.sharded import (DatabaseShard, check_finite_shard, from_process_zero, search_shards,
                                           shard_projection, shard_store_path, together)
from unipr3d_jax.locations import atomic_write
from unipr3d_jax.match_grids import write_match_grid


def evaluate_places(describer: Describer, places: PlaceSet, size_hw, ks=(1, 5, 10), top_k: int | None = None,
                    search: SearchSettings = SearchSettings(), projection: ProjectionSettings = ProjectionSettings(),
                    store_prefix: Path | None = None, store_dtype=np.float32, resume_settings: dict | None = None,
                    resume: bool = True, derived_settings: dict | None = None) -> dict | None:
    """Database pass, query pass, search and Recall@k of one evaluation set; process 0 returns the outcome of
    `score` (the others None). Every process takes part in the passes. `store_prefix`: the descriptors go to the
    memory-mapped files `<prefix>_database.npy` (in `store_dtype`) and `<prefix>_queries.npy` (float32) instead of
    host memory, and with several processes each keeps the database rows it described in its own file
    (`<prefix>_database.process-<i>-of-<n>.npy`) and searches them (`retrieval.sharded`); without, process 0
    searches the gathered database. With `resume_settings` too, each pass records its progress beside its files and
    continues where an earlier run with those settings and the same inputs (the resolved root, the ordered items,
    every image's size and modification time) stopped (`pass_progress`; `resume=False` starts over);
    `derived_settings` are recorded beside them, not compared.
    Every image is checked to exist first, so a missing one fails before minutes of describing."""
    _check_not_empty(places)
    places.check_files()
    load = LoadFrames(places.root, tuple(size_hw))
    passes, descriptors = {}, {}
    for name, items, dtype in (("database", places.database, store_dtype), ("queries", places.queries, np.float32)):
        path = None if store_prefix is None else store_prefix.with_name(f"{store_prefix.name}_{name}.npy")
        progress = None if path is None or resume_settings is None else PassProgress(
            path, dict(resume_settings, **_pass_inputs(places.root, items), pass_name=name,
                       store_dtype=np.dtype(dtype).name), resume, derived_settings)
        descriptors[name] = describer(items, load, desc=f"{places.name} {name}", store_path=path, store_dtype=dtype,
                                      progress=progress, split_store=path is not None and name == "database")
        passes[name] = describer.stats
    database, queries = descriptors["database"], descriptors["queries"]
    if isinstance(database, DatabaseShard) and database.split:
        queries = from_process_zero(queries, (len(places.queries), database.dim))
    elif jax.process_index() != 0:
        return None
    outcome = score(places, database, queries, ks, top_k, search, projection, store_prefix)
    if jax.process_index() != 0:
        return None
    outcome["metrics"].update(describe_seconds=sum(p["seconds"] for p in passes.values()),
                              dino_frames=sum(p["dino_frames"] for p in passes.values()),
                              resumed_items=sum(p["resumed"] for p in passes.values()),
                              described_items=sum(p["described"] for p in passes.values()))
    return outcome


def _pass_inputs(root: Path, items) -> dict:
    """What a pass's descriptors are computed from, beside the model and settings (`provenance`)."""
    return {"data_root": str(Path(root).resolve()), "item_list_sha256": items_digest(items),
            "image_files_sha256": files_digest(items, root)}


def _check_not_empty(places: PlaceSet) -> None:
    if not places.database or not places.queries:
        raise DatasetError(f"{places.name} under {places.root}: {len(places.database)} database and "
                           f"{len(places.queries)} query items; an evaluation needs both (is the folder complete?)")


def score(places: PlaceSet, database: np.ndarray | DatabaseShard, queries: np.ndarray, ks=(1, 5, 10),
          top_k: int | None = None, search: SearchSettings = SearchSettings(),
          projection: ProjectionSettings = ProjectionSettings(), prefix: Path | None = None) -> dict:
    """Search and Recall@k (as percentages) of given descriptors; returns the metrics with the predictions and
    distances. `database`: all its descriptors, or this process's split part (then every process calls this with
    the same queries). With `projection` enabled, database and queries are projected first. `prefix`: where the
    fitted projection (`<prefix>_projection.safetensors`), the projected database and an approximate index
    (`<prefix>_index.safetensors`; with several processes one per process) are saved."""
    _check_not_empty(places)
    shard = database if isinstance(database, DatabaseShard) else DatabaseShard.whole(database)
    if shard.total != len(places.database) or len(queries) != len(places.queries):
        raise ValueError(f"{places.name}: descriptors for {shard.total} database and {len(queries)} query items, "
                         f"but the set has {len(places.database)} and {len(places.queries)}")
    search.check()
    problems = projection.problems()
    if problems:
        raise ValueError("; ".join(problems))
    if not ks or any(not isinstance(k, (int, np.integer)) or k < 1 for k in ks):
        raise ValueError(f"ks must be positive integers, got {tuple(ks)}")
    top_k = top_k or max(ks)
    check_finite_shard(shard, f"{places.name} database", search.chunk_size)
    check_finite_shard(DatabaseShard.whole(queries), f"{places.name} queries", search.chunk_size)
    metrics = {"num_queries": len(queries), "num_database": shard.total, "full_dim": shard.dim}
    start = time.perf_counter()
    if projection.enabled:
        fitted = shard_projection(projection, shard)
        if jax.process_index() == 0 and prefix is not None and not projection.file:
            save_projection(fitted, prefix.with_name(prefix.name + "_projection.safetensors"))
        path = _part_path(prefix, "_database_projected.npy", shard)
        shard = dataclasses.replace(shard, rows=together(lambda: project_rows(shard.rows, fitted, path,
                                                                              search.chunk_size), shard.split))
        queries = fitted(queries)
        metrics.update(projection_whitened=fitted.whiten, projection_samples=fitted.samples,
                       projection_seconds=time.perf_counter() - start)
        start = time.perf_counter()
    distances, predictions = search_shards(queries, shard, top_k,
                                           search.searcher(_part_path(prefix, "_index.safetensors", shard)))
    metrics.update(descriptor_dim=shard.dim, search_backend=search.method())
    if places.positives is not None:
        recalls = recall_at_k(predictions, places.positives, ks)
        metrics.update({f"R@{k}": 100.0 * r for k, r in recalls.items()})
    metrics["search_seconds"] = time.perf_counter() - start
    return {"metrics": metrics, "predictions": predictions, "distances": distances}


def _part_path(prefix: Path | None, suffix: str, shard: DatabaseShard) -> Path | None:
    """`<prefix><suffix>`, or this process's own file of it when the database is split."""
    if prefix is None:
        return None
    path = prefix.with_name(prefix.name + suffix)
    return shard_store_path(path, jax.process_index(), jax.process_count()) if shard.split else path


def write_prediction_images(folder: Path, places: PlaceSet, predictions: np.ndarray, count: int,
                            only_wrong: bool = False) -> list[Path]:
    """One image per query, for the first `count` queries (of those whose first match is wrong, with
    `only_wrong`): the query's first frame and its predictions' first frames, bordered by the set's positives
    (white where the set has none, as MSLS's challenge split). Returns the files written."""
    if only_wrong and places.positives is None:
        raise ValueError(f"{places.name}: has no ground truth, so no prediction is known to be wrong")
    written = []
    for q, row in enumerate(predictions):
        if len(written) == count:
            break
        truth = None if places.positives is None else set(places.positives[q].tolist())
        if only_wrong and row[0] in truth:
            continue
        path = folder / f"{q:06d}_{Path(places.queries[q][0]).stem}.jpg"
        write_match_grid(path, str(places.root / places.queries[q][0]),
                         [str(places.root / places.database[j][0]) for j in row],
                         [None if truth is None else int(j) in truth for j in row])
        written.append(path)
    return written


def write_challenge_submission(path: Path, places: PlaceSet, predictions: np.ndarray) -> None:
    """One line per query: its key then the keys of its predictions (file stems; frames comma-joined)."""

    def key(item) -> str:
        return ",".join(Path(p).stem for p in item)

    lines = [" ".join([key(q)] + [key(places.database[j]) for j in row]) for q, row in zip(places.queries, predictions)]
    atomic_write(path, lambda f: f.write(("\n".join(lines) + "\n").encode()))


def format_table(results: dict, ks) -> str:
    header = ["dataset", *(f"R@{k}" for k in ks), "queries", "database"]
    lines = [" | ".join(header), " | ".join("---" for _ in header)]
    for name, m in results.items():
        recalls = [f"{m[f'R@{k}']:.1f}" if f"R@{k}" in m else "hidden" for k in ks]
        lines.append(" | ".join([name, *recalls, str(m["num_queries"]), str(m["num_database"])]))
    return "\n".join(lines)


def save_results(workdir: Path, results: dict) -> None:
    workdir.mkdir(parents=True, exist_ok=True)
    atomic_write(workdir / "results.json", lambda f: f.write((json.dumps(results, indent=2) + "\n").encode()))
