"""A place index's files: `index.json` (identity, entries, generation and the parts it names) and each process's
part of a generation (descriptors, their entry numbers, an approximate index), every file written atomically and
named by index.json only once it is complete (in a bucket: each uploaded as one object)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from unipr3d_jax.data.records import DatasetError
from unipr3d_jax.locations import atomic_write, load_array
from unipr3d_jax.retrieval.approximate import ApproximateIndex, IndexSettings
from unipr3d_jax.retrieval.projection import Projection, save_projection
from unipr3d_jax.retrieval.sharded import shard_store_path

INDEX_FILE = "index.json"
LEGACY_DESCRIPTORS = "descriptors.npy"  # indexes built before descriptors files were numbered
PROJECTION_FILE = "projection.safetensors"  # the index's projection, when its descriptors are compact


@dataclasses.dataclass(frozen=True)
class IndexPart:
    """The rows one process keeps (all of them for an index built by one process): their descriptors, the entry
    number of each row, and their approximate index file (None: exact search)."""

    descriptors: np.ndarray
    items: np.ndarray
    approximate: Path | None


def part_path(path: Path, process: int, processes: int) -> Path:
    """A file of the index, or with several processes this process's part of it."""
    return path if processes == 1 else shard_store_path(path, process, processes)


def _part_names(generation: int, process: int, processes: int, approximate: IndexSettings) -> dict:
    """The file names of one process's part of an index's generation (as index.json lists them)."""
    def named(stem, suffix):
        return part_path(Path(f"{stem}-{generation}{suffix}"), process, processes).name

    return {"descriptors": named("descriptors", ".npy"),
            "items": named("items", ".npy") if processes > 1 else None,
            "approximate": None if approximate.kind == "exact" else named("approximate", ".safetensors")}


def write_part(index: Path, generation: int, descriptors: np.ndarray, items: np.ndarray,
               approximate: IndexSettings = IndexSettings(), process: int = 0, processes: int = 1) -> None:
    """Writes one process's part of a new generation of the index (its descriptors, their entry numbers and an
    approximate index over them) to new files, each atomically; index.json does not name them yet."""
    index.mkdir(parents=True, exist_ok=True)
    names = _part_names(generation, process, processes, approximate)
    descriptors = np.asarray(descriptors, np.float32)
    atomic_write(index / names["descriptors"], lambda f: np.save(f, descriptors))
    if names["items"]:
        atomic_write(index / names["items"], lambda f: np.save(f, np.asarray(items, np.int64)))
    if names["approximate"]:
        ApproximateIndex.build(descriptors, approximate).save(index / names["approximate"])


def write_meta(index: Path, identity: dict, entries: list, generation: int, processes: int = 1,
               approximate: IndexSettings = IndexSettings(), projection: Projection | None = None,
               build: str | None = None) -> None:
    """Writes the projection, then index.json naming every part of the generation and the `build` that made it
    (`pending`), atomically (a rename, or one object upload): a build stopped at any point leaves the old index
    or the new one, never a mix."""
    meta = {"identity": identity, "entries": entries, "generation": generation, "projection": None,
            "parts": [_part_names(generation, p, processes, approximate) for p in range(processes)], "build": build}
    if projection is not None:  # the first build's, or the same again on an append
        save_projection(projection, index / PROJECTION_FILE)
        meta["projection"] = PROJECTION_FILE
    atomic_write(index / INDEX_FILE, lambda f: f.write(json.dumps(meta).encode()))


def remove_stale(index: Path) -> None:
    """Removes the descriptors, entry numbers and approximate indexes index.json no longer names."""
    kept = {name for part in json.loads((index / INDEX_FILE).read_text())["parts"] for name in part.values()}
    for stale in [*index.glob("descriptors-*.npy"), *index.glob("items-*.npy"),
                  *index.glob("approximate-*.safetensors"), index / LEGACY_DESCRIPTORS]:
        if stale.name not in kept and stale.exists():
            stale.unlink()


def write_index(index: Path, identity: dict, entries: list, descriptors: np.ndarray, generation: int,
                projection: Projection | None = None, approximate: IndexSettings = IndexSettings()) -> None:
    """An index built by one process: its one part, index.json, then the older files removed."""
    write_part(index, generation, descriptors, np.arange(len(descriptors)), approximate)
    write_meta(index, identity, entries, generation, 1, approximate, projection)
    remove_stale(index)


def read_parts(index: Path) -> tuple[dict, list[IndexPart]]:
    """(index.json's contents, its parts with their descriptors memory-mapped); refuses an index whose parts
    disagree. An index written before parts names its one descriptors file (and approximate index) itself."""
    meta_path = index / INDEX_FILE
    try:
        meta = json.loads(meta_path.read_text())
        entries = meta["entries"]
        names = meta.get("parts") or [{"descriptors": meta.get("descriptors", LEGACY_DESCRIPTORS), "items": None,
                                       "approximate": meta.get("approximate")}]
        parts = [IndexPart(_read_array(index / n["descriptors"], meta_path),
                           _read_array(index / n["items"], meta_path) if n["items"] else np.arange(len(entries)),
                           None if n["approximate"] is None else index / n["approximate"]) for n in names]
    except DatasetError:  # a part that cannot be read, named already
        raise
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise DatasetError(f"{meta_path}: not a readable place index ({error!r})") from error
    counts = [len(p.descriptors) for p in parts]
    numbers = np.sort(np.concatenate([p.items for p in parts]))
    if (any(p.descriptors.ndim != 2 or len(p.items) != len(p.descriptors) for p in parts)
            or not np.array_equal(numbers, np.arange(len(entries)))):
        each = f" ({' + '.join(map(str, counts))} in its {len(parts)} parts)" if len(parts) > 1 else ""
        raise DatasetError(f"{index}: holds {sum(counts)} descriptors{each} but {INDEX_FILE} lists {len(entries)} "
                           "items; the index is damaged, build it again")
    return meta, parts


def _read_array(path: Path, meta_path: Path) -> np.ndarray:
    try:
        return load_array(path)
    except (OSError, ValueError) as error:
        raise DatasetError(f"{path}: a part of {meta_path} cannot be read ({error})") from error


def read_index(index: Path) -> tuple[dict, np.ndarray]:
    """(index.json's contents, every descriptor in entry order: memory-mapped when one process built a local
    index)."""
    meta, parts = read_parts(index)
    if len(parts) == 1:
        return meta, parts[0].descriptors
    whole = np.zeros((len(meta["entries"]), parts[0].descriptors.shape[1]), np.float32)
    for part in parts:
        whole[part.items] = part.descriptors
    return meta, whole

