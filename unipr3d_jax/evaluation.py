"""Recall@k evaluation of a model on an evaluation set (describe, search, score) and its reports.

Evaluation sets are named in `unipr3d_jax.data.registry`; descriptors come from `unipr3d_jax.inference`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np

from unipr3d_jax.data.pipelines import LoadFrames
from unipr3d_jax.data.records import DatasetError, PlaceSet
from unipr3d_jax.inference import Describer
from unipr3d_jax.pass_progress import PassProgress
from unipr3d_jax.retrieval import exact, recall_at_k
from unipr3d_jax.match_grids import write_match_grid


SEARCH_MODES = ("stream", "resident")


def evaluate_places(describer: Describer, places: PlaceSet, size_hw, ks=(1, 5, 10), top_k: int | None = None,
                    store_prefix: Path | None = None, store_dtype=np.float32, chunk_size: int = 65536,
                    search_mode: str = "stream", search_backend: str = "auto",
                    resume_settings: dict | None = None, resume: bool = True) -> dict | None:
    """Database pass, query pass, search and Recall@k of one evaluation set. Every process takes part in the
    passes; process 0 searches and returns the outcome of `score` (the others None). `store_prefix`: the
    descriptors go to the memory-mapped files `<prefix>_database.npy` (in `store_dtype`) and `<prefix>_queries.npy`
    (float32) instead of host memory; with `resume_settings` too, each pass records its progress beside its file
    and continues where an earlier run with those settings stopped (`pass_progress`; `resume=False` starts over).
    Every image is checked to exist first, so a missing one fails before minutes of describing."""
    _check_not_empty(places)
    places.check_files()
    load = LoadFrames(places.root, tuple(size_hw))
    passes, descriptors = {}, {}
    for name, items, dtype in (("database", places.database, store_dtype), ("queries", places.queries, np.float32)):
        path = None if store_prefix is None else store_prefix.with_name(f"{store_prefix.name}_{name}.npy")
        progress = None if path is None or resume_settings is None else PassProgress(
            path, dict(resume_settings, pass_name=name, store_dtype=np.dtype(dtype).name), resume)
        descriptors[name] = describer(items, load, desc=f"{places.name} {name}", store_path=path, store_dtype=dtype,
                                      progress=progress)
        passes[name] = describer.stats
    if jax.process_index() != 0:
        return None
    outcome = score(places, descriptors["database"], descriptors["queries"], ks, top_k, chunk_size, search_mode,
                    search_backend)
    outcome["metrics"].update(describe_seconds=sum(p["seconds"] for p in passes.values()),
                              dino_frames=sum(p["dino_frames"] for p in passes.values()),
                              resumed_items=sum(p["resumed"] for p in passes.values()),
                              described_items=sum(p["described"] for p in passes.values()))
    return outcome


def _check_not_empty(places: PlaceSet) -> None:
    if not places.database or not places.queries:
        raise DatasetError(f"{places.name} under {places.root}: {len(places.database)} database and "
                           f"{len(places.queries)} query items; an evaluation needs both (is the folder complete?)")


def score(places: PlaceSet, database: np.ndarray, queries: np.ndarray, ks=(1, 5, 10), top_k: int | None = None,
          chunk_size: int = 65536, search_mode: str = "stream", search_backend: str = "auto") -> dict:
    """Search and Recall@k (as percentages) of given descriptors; returns the metrics with the predictions and
    distances. `search_mode`: "stream" reads the database chunk by chunk (any size) with `search_backend`
    (`retrieval.search_backend`), "resident" holds it split over this process's devices (it must fit their memory
    together; JAX only)."""
    _check_not_empty(places)
    if len(database) != len(places.database) or len(queries) != len(places.queries):
        raise ValueError(f"{places.name}: descriptors for {len(database)} database and {len(queries)} query items, "
                         f"but the set has {len(places.database)} and {len(places.queries)}")
    if search_mode not in SEARCH_MODES:
        raise ValueError(f"search_mode must be one of {SEARCH_MODES}, got {search_mode!r}")
    backend = exact.search_backend(search_backend) if search_mode == "stream" else "jax"
    if search_mode == "resident" and search_backend == "faiss":
        raise ValueError("search_mode 'resident' searches with JAX; the faiss backend streams (search_mode 'stream')")
    if not ks or any(not isinstance(k, (int, np.integer)) or k < 1 for k in ks):
        raise ValueError(f"ks must be positive integers, got {tuple(ks)}")
    top_k = top_k or max(ks)
    exact.check_finite_rows(database, f"{places.name} database", chunk_size)
    exact.check_finite_rows(queries, f"{places.name} queries", chunk_size)
    start = time.perf_counter()
    if search_mode == "stream":
        distances, predictions = exact.search(queries, database, top_k, chunk_size, backend=backend)
    else:
        distances, predictions = exact.resident_search(queries, database, top_k)
    metrics = {"num_queries": len(queries), "num_database": len(database), "descriptor_dim": int(database.shape[1]),
               "search_backend": backend}
    if places.positives is not None:
        recalls = recall_at_k(predictions, places.positives, ks)
        metrics.update({f"R@{k}": 100.0 * r for k, r in recalls.items()})
    metrics["search_seconds"] = time.perf_counter() - start
    return {"metrics": metrics, "predictions": predictions, "distances": distances}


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
    path.write_text("\n".join(lines) + "\n")


def format_table(results: dict, ks) -> str:
    header = ["dataset", *(f"R@{k}" for k in ks), "queries", "database"]
    lines = [" | ".join(header), " | ".join("---" for _ in header)]
    for name, m in results.items():
        recalls = [f"{m[f'R@{k}']:.1f}" if f"R@{k}" in m else "hidden" for k in ks]
        lines.append(" | ".join([name, *recalls, str(m["num_queries"]), str(m["num_database"])]))
    return "\n".join(lines)


def save_results(workdir: Path, results: dict) -> None:
    workdir.mkdir(parents=True, exist_ok=True)
    staging = workdir / "results.json.partial"
    staging.write_text(json.dumps(results, indent=2) + "\n")
    staging.replace(workdir / "results.json")
