"""Recall@k evaluation on the standard benchmarks: dataset registry, descriptor computation, search, reports.

Each dataset lives in its own folder under the data root (the names in `DATASET_FOLDERS`); the bundled SALAD lists
make Nordland, SPED and MSLS val's queries available without images when descriptors are given.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from unipr3d_jax.data import msls, pittsburgh, robotcar, salad_lists, vg_format
from unipr3d_jax.data.pipelines import eval_stream, to_iterator
from unipr3d_jax.data.records import PlaceSet
from unipr3d_jax.retrieval import DescriptorStore, recall_at_k, search

DATASET_FOLDERS = {
    "msls_val": "msls", "msls_challenge": "msls", "msls_val_seq": "msls", "pitts30k_test": "pittsburgh",
    "pitts250k_test": "pittsburgh", "nordland": "nordland", "sped": "sped", "tokyo247": "tokyo247",
    "sfxl_v1": "sf_xl", "sfxl_v2": "sf_xl", "sfxl_night": "sf_xl", "sfxl_occlusion": "sf_xl",
    "nordland_seq": "nordland_filtered", "oxford1": "robotcar/1", "oxford2": "robotcar/2",
    "oxford1_25m": "robotcar/1", "oxford2_25m": "robotcar/2",
}
SEQUENCE_DATASETS = {"msls_val_seq", "nordland_seq", "oxford1", "oxford2", "oxford1_25m", "oxford2_25m"}


def load_dataset(name: str, data_root, sequence_length: int = 5) -> PlaceSet:
    """The evaluation set `name` with its own positive rule and threshold."""
    if name not in DATASET_FOLDERS:
        raise ValueError(f"unknown dataset {name!r}; choose from {sorted(DATASET_FOLDERS)}")
    root = Path(data_root) / DATASET_FOLDERS[name]
    readers = {
        "msls_val": lambda: salad_lists.msls_val(root),
        "msls_challenge": lambda: msls.msls_places(root, msls.TEST_CITIES, split="test"),
        "msls_val_seq": lambda: msls.msls_places(root, msls.VAL_CITIES, length=sequence_length),
        "pitts30k_test": lambda: salad_lists.pitts30k_test(root),
        "pitts250k_test": lambda: pittsburgh.pittsburgh(root, "pitts250k_test"),
        "nordland": lambda: salad_lists.nordland(root),
        "sped": lambda: salad_lists.sped(root),
        "tokyo247": lambda: vg_format.tokyo247(root),
        "nordland_seq": lambda: vg_format.nordland_sequences(root, sequence_length),
        "oxford1": lambda: robotcar.robotcar_sequences(root, sequence_length, radius=2.0),
        "oxford2": lambda: robotcar.robotcar_sequences(root, sequence_length, radius=2.0),
        "oxford1_25m": lambda: robotcar.robotcar_sequences(root, sequence_length, radius=25.0),
        "oxford2_25m": lambda: robotcar.robotcar_sequences(root, sequence_length, radius=25.0),
    }
    for queries in vg_format.SF_XL_QUERIES:
        readers["sfxl_" + queries.removeprefix("queries_")] = functools.partial(vg_format.sf_xl, root, queries)
    return readers[name]()


@functools.lru_cache(maxsize=4)
def jitted_apply(model):
    """One compiled forward per model, shared by the database and query passes of every dataset."""
    return jax.jit(model.apply)


def compute_descriptors(model, variables, places: PlaceSet, part: str, size_hw, batch_size: int, workers: int = 0,
                        store_path: Path | None = None, store_dtype=np.float32) -> np.ndarray:
    """Descriptors of the database or the queries in order; written to a memory-mapped file if `store_path`."""
    items = getattr(places, part)
    describe = jitted_apply(model)
    dim = model.config.descriptor_dim
    store = DescriptorStore(store_path, len(items), dim, store_dtype) if store_path else None
    rows = []
    batches = to_iterator(eval_stream(places, part, size_hw, batch_size), workers=workers)
    for batch in tqdm(batches, total=-(-len(items) // batch_size), desc=f"{places.name} {part}", unit="batch"):
        descriptors = np.asarray(describe(variables, batch["images"]))[batch["valid"]]
        if store is not None:
            store.append(descriptors)
        else:
            rows.append(descriptors)
    return store.close() if store is not None else np.concatenate(rows)


def evaluate(places: PlaceSet, database: np.ndarray, queries: np.ndarray, ks=(1, 5, 10), top_k: int | None = None,
             chunk_size: int = 65536) -> dict:
    """Search and Recall@k (as percentages); returns the metrics with the predictions and distances."""
    if len(database) != len(places.database) or len(queries) != len(places.queries):
        raise ValueError(f"{places.name}: descriptors for {len(database)} database and {len(queries)} query items, "
                         f"but the set has {len(places.database)} and {len(places.queries)}")
    top_k = top_k or max(ks)
    start = time.perf_counter()
    distances, predictions = search(queries, database, top_k, chunk_size)
    metrics = {"num_queries": len(queries), "num_database": len(database), "descriptor_dim": int(database.shape[1])}
    if places.positives is not None:
        recalls = recall_at_k(predictions, places.positives, ks)
        metrics.update({f"R@{k}": 100.0 * r for k, r in recalls.items()})
    metrics["search_seconds"] = time.perf_counter() - start
    return {"metrics": metrics, "predictions": predictions, "distances": distances}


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
