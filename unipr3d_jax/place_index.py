"""Place search over your own images or videos.

    python -m unipr3d_jax.place_index build --images street/ --checkpoint converted/unipr3d --index my_index
    python -m unipr3d_jax.place_index query --index my_index --images new_photos/ --visualize out/

An index holds the descriptors of its items (single images, or sliding windows of `--sequence-length` frames over an
ordered folder or video, anchor frame first), the item paths, optional positions, and the identity of the model
that made it; adding images to an index appends, and an index made by another model is refused. Its first build can
make the descriptors compact (`--projection FILE`, or `--projection-dim N` fitted on the first build's images) and
give it an approximate index (`--index-kind ivf_flat|ivf_pq|hnsw`, rebuilt over every item on each build); both
stay with the index (docs/evaluation.md says what each costs in recall).

With `--num-processes N --process-id I --coordinator-address HOST:PORT` (one command per process, as for eval.py,
over one index folder that every process sees) each process keeps the descriptors its devices described as its own
part of the index and searches them, and the per-process lists are merged (`retrieval.sharded`). An index built by
N processes is appended to by N and queried by N or by one.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from unipr3d_jax.cli import add_batch_size, add_image_size, positive_float, positive_int
from unipr3d_jax.data.pipelines import LoadFrames
from unipr3d_jax.data.records import DatasetError
from unipr3d_jax.data.sequences import anchor_first
from unipr3d_jax.data.tables import as_numbers, read_csv
from unipr3d_jax.data.vg_format import IMAGE_SUFFIXES, VG_NAME_FIELDS, utm_of
from unipr3d_jax.folder_lock import FolderLock
from unipr3d_jax.match_grids import write_match_grid
from unipr3d_jax.pass_progress import PassProgress, ResumeRefused
from unipr3d_jax.retrieval import search
from unipr3d_jax.retrieval.approximate import INDEX_KINDS, ApproximateIndex, IndexSettings
from unipr3d_jax.retrieval.projection import Projection, ProjectionSettings, load_projection, save_projection
from unipr3d_jax.retrieval.sharded import (DatabaseShard, merge_lists, search_shards, shard_projection,
                                           shard_store_path, together)

INDEX_FILE = "index.json"
LEGACY_DESCRIPTORS = "descriptors.npy"  # indexes built before descriptors files were numbered
BUILD_LOCK = "build.lock"  # held by the build running on the index
PENDING_FILE = "pending.npy"  # a running or interrupted build's descriptors, with its progress record beside it
PROJECTION_FILE = "projection.safetensors"  # the index's projection, when its descriptors are compact
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv")
EARTH_RADIUS = 6371000.0


def model_identity(model, variables) -> str:
    """A fingerprint of the model's sizes and of its heads' weights (which every checkpoint trains): descriptors
    of different models are not comparable. How it computes (dtype, attention kernel, remat, parameter layout) is
    not part of it."""
    import jax

    sizes = model.config.backbone.replace(compute_dtype="float32", attention_implementation=None, remat="none",
                                          scan_layers=False)
    digest = hashlib.sha256(model.config.heads.__repr__().encode() + sizes.__repr__().encode())
    for head in ("geo_salad_head", "dino_salad_head"):
        for leaf in jax.tree.leaves(variables["params"][head]):
            digest.update(np.asarray(leaf, np.float32).tobytes())
    return digest.hexdigest()[:16]


def list_frames(source: Path, frames_dir: Path, video_stride: int = 10, write: bool = True) -> list[Path]:
    """Images of a folder (sorted by name) or every `video_stride`-th frame of a video, written as JPEGs (with
    `write`; without, only named: another process writes them)."""
    import cv2

    if source.is_dir():
        frames = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    elif source.suffix.lower() in VIDEO_SUFFIXES:
        capture = cv2.VideoCapture(str(source))
        if not capture.isOpened():
            raise DatasetError(f"{source}: cannot open the video")
        if write:
            frames_dir.mkdir(parents=True, exist_ok=True)
        frames, number = [], 0
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            if number % video_stride == 0:
                frames.append(frames_dir / f"{source.stem}_{number:07d}.jpg")
                if write:
                    cv2.imwrite(str(frames[-1]), frame)
            number += 1
    else:
        raise DatasetError(f"{source}: expected a folder of images or a video ({'/'.join(VIDEO_SUFFIXES)})")
    if not frames:
        raise DatasetError(f"{source}: no images found")
    return [f.absolute() for f in frames]


def read_positions(path: Path) -> dict[str, tuple[float, float]]:
    """`name,x,y` in metres or `name,lat,lon` in degrees (projected to local metres) per image file name; a value
    that is not a finite number is refused naming its row."""
    header = read_csv(path, ("name",))
    if not header["name"]:
        raise DatasetError(f"{path}: no rows")
    if {"x", "y"} <= set(header):
        xs, ys = (as_numbers(header[c], path, c) for c in ("x", "y"))
        return dict(zip(header["name"], zip(xs, ys)))
    if {"lat", "lon"} <= set(header):
        lats, lons = (as_numbers(header[c], path, c) for c in ("lat", "lon"))
        scale = EARTH_RADIUS * math.cos(math.radians(lats[0]))
        return {name: (math.radians(lon) * scale, math.radians(lat) * EARTH_RADIUS)
                for name, lat, lon in zip(header["name"], lats, lons)}
    raise DatasetError(f"{path}: expected columns name,x,y (metres) or name,lat,lon (degrees), got {sorted(header)}")


def positions_of(frames: list[Path], csv: str | None) -> dict[str, tuple[float, float]]:
    """Positions by image name: from the CSV when one is given, else the UTM in "@"-format file names when every
    frame has one (unipr3d_jax.data.vg_format), else none."""
    if csv:
        return read_positions(Path(csv))
    if not all(len(f.name.split("@")) == VG_NAME_FIELDS for f in frames):
        return {}
    return {f.name: tuple(xy) for f, xy in zip(frames, utm_of([str(f) for f in frames]).tolist())}


def make_items(frames: list[Path], sequence_length: int) -> list[list[str]]:
    if sequence_length == 1:
        return [[str(f)] for f in frames]
    if len(frames) < sequence_length:
        raise DatasetError(f"{len(frames)} frames cannot make a sequence of {sequence_length}")
    return [[str(p) for p in anchor_first(frames[i:i + sequence_length])]
            for i in range(len(frames) - sequence_length + 1)]


def describe(model, variables, items: list[list[str]], size_hw, batch_size: int,
             progress: PassProgress | None = None, projection: Projection | None = None,
             split: bool = False) -> tuple[np.ndarray | DatabaseShard, dict]:
    """(descriptors, the pass's stats) of the items `make_items` made, on every device, projected with
    `projection`; the frames that overlapping windows share go through DINOv2 once (unipr3d_jax.inference). With
    `progress`, into its store, continuing what an interrupted build of the same items left there; with `split`
    too, each process keeps its own rows in its own part of that store (a `DatabaseShard`)."""
    from unipr3d_jax.inference import Describer

    describer = Describer(model, variables, batch_size=batch_size, projection=projection)
    descriptors = describer(items, LoadFrames(Path(), tuple(size_hw)), desc="describing",
                            store_path=None if progress is None else progress.store, progress=progress,
                            split_store=split)
    return descriptors, describer.stats


def _pending(index: Path, identity: dict, items: list[list[str]], process: int, processes: int) -> PassProgress:
    """The store of this build's descriptors until the index names them (with several processes, each its own
    part): an interrupted build of the same items continues there; one of other items or settings is described
    again from the start."""
    digest = hashlib.sha256(json.dumps(items).encode()).hexdigest()
    progress = PassProgress(index / PENDING_FILE, {"identity": identity, "items_sha256": digest})
    own = progress.at(_part_path(index / PENDING_FILE, process, processes))
    try:
        own.items_done(len(items))
    except ResumeRefused:
        print(f"{own.store}: the unfinished build left there was of other images or settings; describing from the "
              "start", file=sys.stderr)
        progress = PassProgress(progress.store, progress.settings, resume=False)
    return progress


def _part_path(path: Path, process: int, processes: int) -> Path:
    """A file of the index, or with several processes this process's part of it."""
    return path if processes == 1 else shard_store_path(path, process, processes)


def _item_position(item, positions):
    return positions.get(Path(item[0]).name) if positions else None


def build(args) -> int:
    """One build at a time per index (a second is refused naming the first; process 0 holds the lock for all):
    each appends to what the last left."""
    import jax

    lock = FolderLock(Path(args.index), BUILD_LOCK, "a running place index build",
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


def _approximate_settings(index: Path, parts: list[IndexPart] | None, args) -> IndexSettings:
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


def _build(args) -> int:
    import jax

    from unipr3d_jax import load_unipr3d

    process, processes = jax.process_index(), jax.process_count()
    split, lead = processes > 1, process == 0
    model, variables = load_unipr3d(args.checkpoint)
    index = Path(args.index)
    old, old_parts = read_parts(index) if (index / INDEX_FILE).is_file() else (None, None)
    if old is not None and len(old_parts) != processes:
        raise ValueError(f"{index}: built by {len(old_parts)} process(es); append to it with as many (this build "
                         f"runs on {processes})")
    projection, fit_dim = _projection(index, old, args)
    approximate = _approximate_settings(index, old_parts, args)
    identity = {"model": model_identity(model, variables), "checkpoint": str(args.checkpoint),
                "descriptor_dim": fit_dim or (projection.dim if projection else model.config.descriptor_dim),
                "sequence_length": args.sequence_length, "size": list(args.image_size)}
    if old is not None:
        clash = {k: (old["identity"][k], identity[k]) for k in ("model", "descriptor_dim", "sequence_length", "size")
                 if old["identity"][k] != identity[k]}
        if clash:
            raise ValueError(f"{index} was built with other settings {clash} (stored, requested); use a new index")
    # Process 0 writes a video's frames; the others go on once they are there.
    frames = together(lambda: list_frames(Path(args.images), index / "frames", args.video_stride, write=lead), split)
    positions = positions_of(frames, args.positions)
    items = make_items(frames, args.sequence_length)
    pending = _pending(index, dict(identity, projection_from=str(args.projection or "")), items, process, processes)
    described, stats = describe(model, variables, items, args.image_size, args.batch_size, pending, projection, split)
    shard = described if split else DatabaseShard.whole(described)
    if fit_dim:
        projection = shard_projection(ProjectionSettings(dim=fit_dim, whiten=args.whiten, normalize=True), shard)
        shard = dataclasses.replace(shard, rows=projection(shard.rows))
    entries = [{"item": item, "position": _item_position(item, positions)} for item in items]
    rows, numbers = np.asarray(shard.rows, np.float32), shard.indices
    if old is not None:
        own = old_parts[process]
        rows = np.concatenate([own.descriptors, rows])
        numbers = np.concatenate([own.items, numbers + len(old["entries"])])
        entries = old["entries"] + entries
    generation = 0 if old is None else old.get("generation", 0) + 1
    together(lambda: write_part(index, generation, rows, numbers, approximate, process, processes), split)
    together(lambda: write_meta(index, identity, entries, generation, processes, approximate, projection)
             if lead else None, split)
    own_pending = pending.at(_part_path(pending.store, process, processes))
    for part in (own_pending.path, own_pending.store):  # after the index names them: a kill before keeps them
        part.unlink()
    if lead:
        remove_stale(index)
        resumed = f", {stats['resumed']} of them described by an interrupted build" if stats["resumed"] else ""
        searched = "" if approximate.kind == "exact" else f", {approximate.kind} index"
        over = f" in {processes} parts" if split else ""
        print(f"{index}: {len(entries)} items ({len(items)} added{resumed}), descriptors "
              f"({len(entries)}, {rows.shape[1]}){over}{searched}")
    return 0


@dataclasses.dataclass(frozen=True)
class IndexPart:
    """The rows one process keeps (all of them for an index built by one process): their descriptors, the entry
    number of each row, and their approximate index file (None: exact search)."""

    descriptors: np.ndarray
    items: np.ndarray
    approximate: Path | None


def _part_names(generation: int, process: int, processes: int, approximate: IndexSettings) -> dict:
    """The file names of one process's part of an index's generation (as index.json lists them)."""
    def named(stem, suffix):
        return _part_path(Path(f"{stem}-{generation}{suffix}"), process, processes).name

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
    _atomic_write(index / names["descriptors"], lambda f: np.save(f, descriptors))
    if names["items"]:
        _atomic_write(index / names["items"], lambda f: np.save(f, np.asarray(items, np.int64)))
    if names["approximate"]:
        ApproximateIndex.build(descriptors, approximate).save(index / names["approximate"])


def write_meta(index: Path, identity: dict, entries: list, generation: int, processes: int = 1,
               approximate: IndexSettings = IndexSettings(), projection: Projection | None = None) -> None:
    """Writes the projection, then index.json naming every part of the generation, by an atomic rename: a build
    stopped at any point leaves the old index or the new one, never a mix."""
    meta = {"identity": identity, "entries": entries, "generation": generation, "projection": None,
            "parts": [_part_names(generation, p, processes, approximate) for p in range(processes)]}
    if projection is not None:  # the first build's, or the same again on an append
        save_projection(projection, index / PROJECTION_FILE)
        meta["projection"] = PROJECTION_FILE
    _atomic_write(index / INDEX_FILE, lambda f: f.write(json.dumps(meta).encode()))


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
        return np.load(path, mmap_mode="r")
    except (OSError, ValueError) as error:
        raise DatasetError(f"{path}: a part of {meta_path} cannot be read ({error})") from error


def read_index(index: Path) -> tuple[dict, np.ndarray]:
    """(index.json's contents, every descriptor in entry order: memory-mapped when one process built the index)."""
    meta, parts = read_parts(index)
    if len(parts) == 1:
        return meta, parts[0].descriptors
    whole = np.zeros((len(meta["entries"]), parts[0].descriptors.shape[1]), np.float32)
    for part in parts:
        whole[part.items] = part.descriptors
    return meta, whole


def _atomic_write(path: Path, write) -> None:
    staging = path.with_name(path.name + ".partial")
    with open(staging, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(staging, path)


def _search_parts(descriptors: np.ndarray, parts: list[IndexPart], total: int, k: int, args):
    """(distances, entry numbers) of the k nearest entries: with several processes each searches its own part and
    the lists are merged over processes; one process searches every part and merges them itself."""
    import jax

    split = jax.process_count() > 1
    if split and jax.process_count() != len(parts):
        raise ValueError(f"{args.index}: built by {len(parts)} processes; query it with as many, or with one "
                         f"(this query runs on {jax.process_count()})")

    def searcher(part):
        if part.approximate is None:
            return search
        approximate = ApproximateIndex.load(part.approximate)
        return lambda queries, rows, k: approximate.search(queries, k, nprobe=args.nprobe, ef_search=args.ef_search)

    own = [parts[jax.process_index()]] if split else parts
    found = [search_shards(descriptors, DatabaseShard(p.descriptors, p.items, total, split), k, searcher(p))
             for p in own]
    if len(found) == 1:
        return found[0]
    return merge_lists(np.stack([d for d, _ in found]), np.stack([i for _, i in found]), k)


def query(args) -> int:
    import jax

    from unipr3d_jax import load_unipr3d

    lead = jax.process_index() == 0
    index = Path(args.index)
    meta, parts = read_parts(index)
    identity = meta["identity"]
    model, variables = load_unipr3d(args.checkpoint or identity["checkpoint"])
    if model_identity(model, variables) != identity["model"]:
        raise ValueError(f"{index} was built by another model; query it with the same checkpoint")
    frames = together(lambda: list_frames(Path(args.images), Path(args.visualize or index) / "query_frames",
                                          args.video_stride, write=lead), jax.process_count() > 1)
    items = make_items(frames, identity["sequence_length"])
    projection = load_projection(index / meta["projection"]) if meta.get("projection") else None
    descriptors, _ = describe(model, variables, items, identity["size"], args.batch_size, projection=projection)
    total = len(meta["entries"])
    distances, neighbours = _search_parts(descriptors, parts, total, min(args.top_k, total), args)
    if not lead:
        return 0
    positions = positions_of(frames, args.positions)
    for q, item in enumerate(items):
        print(f"{item[0]}:")
        here = _item_position(item, positions)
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
            write_match_grid(Path(args.visualize) / f"{Path(item[0]).stem}_matches.jpg", item[0],
                             [m["item"][0] for m in matches], correct)
    return 0


def _join_processes(args) -> None:
    """jax.distributed over the processes the flags name (nothing for one)."""
    from ml_collections import ConfigDict

    from unipr3d_jax.sharding import DISTRIBUTED_DEFAULTS, check_coordinator_address, initialize_distributed

    if args.num_processes == 1:
        return
    if not args.coordinator_address or not 0 <= args.process_id < args.num_processes:
        raise ValueError(f"--num-processes {args.num_processes}: needs --coordinator-address host:port and a "
                         f"--process-id in 0..{args.num_processes - 1} (got {args.coordinator_address!r}, "
                         f"{args.process_id})")
    check_coordinator_address(args.coordinator_address, "--coordinator-address")
    initialize_distributed(ConfigDict(dict(DISTRIBUTED_DEFAULTS, enabled=True, num_processes=args.num_processes,
                                           coordinator_address=args.coordinator_address, process_id=args.process_id)))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m unipr3d_jax.place_index", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name in ("build", "query"):
        sub = commands.add_parser(name)
        sub.add_argument("--images", required=True, help="folder of images (ordered by name) or a video")
        sub.add_argument("--index", required=True, help="index directory")
        sub.add_argument("--positions", help="CSV name,x,y (metres) or name,lat,lon (degrees) per image name; "
                         "default: the UTM of \"@\"-format file names, when every image has one")
        sub.add_argument("--video-stride", type=positive_int, default=10, help="keep every n-th video frame")
        add_batch_size(sub, 8)
        if name == "build":
            sub.add_argument("--checkpoint", required=True)
            sub.add_argument("--sequence-length", type=positive_int, default=1)
            add_image_size(sub, (392, 518))
            compact = sub.add_argument_group("compact descriptors (first build only; the index keeps them)")
            compact.add_argument("--projection", help="a fitted projection file (eval.py writes them) to apply")
            compact.add_argument("--projection-dim", type=positive_int, default=0,
                                 help="fit PCA to this many dimensions on the first build's descriptors")
            compact.add_argument("--whiten", action="store_true", help="whiten the fitted PCA")
            approximate = sub.add_argument_group("approximate index (default: the index's own, or exact search)")
            approximate.add_argument("--index-kind", choices=INDEX_KINDS)
            defaults = IndexSettings()
            for key in ("nlist", "pq_m", "pq_bits", "hnsw_m"):
                approximate.add_argument(f"--{key.replace('_', '-')}", type=positive_int,
                                         default=getattr(defaults, key))
        else:
            sub.add_argument("--checkpoint", help="default: the one the index was built with")
            sub.add_argument("--top-k", type=positive_int, default=5)
            sub.add_argument("--nprobe", type=positive_int, help="IVF cells visited (default: the build's)")
            sub.add_argument("--ef-search", type=positive_int, help="HNSW candidates kept (default: the build's)")
            sub.add_argument("--visualize", help="folder for one image grid per query")
            sub.add_argument("--radius", type=positive_float, default=25.0, help="metres for a green border")
        several = sub.add_argument_group("several processes (one command each, over one shared index folder)")
        several.add_argument("--num-processes", type=positive_int, default=1)
        several.add_argument("--process-id", type=int, default=0, help="this process's number, 0 to N - 1")
        several.add_argument("--coordinator-address", default="", help="host:port of process 0 (jax.distributed)")
    args = parser.parse_args(argv)
    try:
        _join_processes(args)
        return build(args) if args.command == "build" else query(args)
    except (ValueError, OSError) as error:  # DatasetError included: bad images, positions, videos or indexes
        print(f"error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
