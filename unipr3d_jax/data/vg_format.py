"""The "@" file-name format of gmberton's VPR-datasets-downloader (Tokyo 24/7, SF-XL, filtered Nordland).

A name `@E@N@zone@letter@lat@lon@pano@tile@heading@pitch@roll@height@timestamp@note@.jpg` splits on "@" into 16
fields: [1] UTM easting, [2] northing; filtered Nordland keeps its frame number in [7].
"""

from __future__ import annotations

import logging
import math
import os
from collections import Counter
from pathlib import Path

import numpy as np

from unipr3d_jax.data.geometry import lax_sequence_positives, radius_positives
from unipr3d_jax.data.records import DatasetError, PlaceSet, check_inside_root
from unipr3d_jax.data.sequences import anchor_first, consecutive_windows

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")  # what the decoder reads
VG_NAME_FIELDS = 16
SF_XL_QUERIES = ("queries_v1", "queries_v2", "queries_night", "queries_occlusion")
_log = logging.getLogger(__name__)


def list_images(root: Path, folder: str) -> list[str]:
    """Images under root/folder, relative to root: the lines of `<folder>_images_paths.txt` when that file
    exists next to the folder (SF-XL's database), else every image found recursively, sorted."""
    directory = root / folder
    listing = directory.parent / f"{directory.name}_images_paths.txt"
    if listing.is_file():
        lines = [line.strip() for line in listing.read_text().splitlines() if line.strip()]
        paths = [f"{folder}/{line}" for line in lines]
        for row, path in enumerate(paths):
            check_inside_root(path, listing, row)
        missing = [row for row, path in enumerate(paths) if not (root / path).is_file()]
        if missing:
            raise DatasetError(f"{listing}: {len(missing)} listed image(s) do not exist under {root}, e.g. row "
                               f"{missing[0]} ({paths[missing[0]]})")
        return paths
    if not directory.is_dir():
        raise DatasetError(f"{directory}: missing")
    files = [p for p in directory.rglob("*") if p.is_file()]
    found = sorted(p for p in files if p.suffix.lower() in IMAGE_SUFFIXES)
    others = Counter(p.suffix.lower() or "(no suffix)" for p in files if p.suffix.lower() not in IMAGE_SUFFIXES)
    skipped = ", ".join(f"{count} {suffix}" for suffix, count in sorted(others.items()))
    if not found:
        raise DatasetError(f"{directory}: no {'/'.join(IMAGE_SUFFIXES)} images"
                           + (f" (only {skipped})" if others else ""))
    if others:
        _log.warning("%s: %d images; left out files of other kinds: %s", directory, len(found), skipped)
    return [p.relative_to(root).as_posix() for p in found]


def name_fields(path: str) -> list[str]:
    fields = Path(path).name.split("@")
    if len(fields) != VG_NAME_FIELDS:
        raise DatasetError(f"{path}: expected 15 '@' in the file name (16 fields), found {len(fields) - 1}")
    return fields


def utm_of(paths: list[str]) -> np.ndarray:
    """(easting, northing) of each file from fields 1 and 2 of its name; refused naming the file unless both are
    finite numbers."""
    xy = []
    for path in paths:
        fields = name_fields(path)
        try:
            east, north = float(fields[1]), float(fields[2])
        except ValueError:
            raise DatasetError(f"{path}: the easting/northing fields {fields[1]!r}, {fields[2]!r} are not "
                               "numbers") from None
        if not (math.isfinite(east) and math.isfinite(north)):
            raise DatasetError(f"{path}: the easting/northing fields {fields[1]!r}, {fields[2]!r} are not finite")
        xy.append((east, north))
    return np.asarray(xy, np.float64).reshape(-1, 2)


def vg_places(root, database: str = "images/test/database", queries: str = "images/test/queries",
              radius: float = 25.0, name: str | None = None) -> PlaceSet:
    """Single-image set in the "@" format; every query is kept (one without positives counts as a miss)."""
    root = Path(root)
    db, q = list_images(root, database), list_images(root, queries)
    positives = radius_positives(utm_of(db), utm_of(q), radius)
    return PlaceSet(name or f"{root.name}:{queries}", root, tuple((p,) for p in db), tuple((p,) for p in q),
                    tuple(positives))


def own_folders(database_folder, queries_folder, radius: float = 25.0) -> PlaceSet:
    """A user's own "@"-format database and queries folders (the layout of VPR-datasets-downloader, which
    VPR-methods-evaluation scores with --database_folder/--queries_folder), positives within `radius` metres."""
    database, queries = Path(database_folder).absolute(), Path(queries_folder).absolute()
    if database == queries or database in queries.parents or queries in database.parents:
        raise DatasetError(f"the database folder {database} and the queries folder {queries} must not contain each "
                           "other (a folder's images are found recursively)")
    root = Path(os.path.commonpath([database, queries]))
    return vg_places(root, database.relative_to(root).as_posix(), queries.relative_to(root).as_posix(), radius,
                     "folders")


def tokyo247(root, radius: float = 25.0) -> PlaceSet:
    return vg_places(root, radius=radius, name="tokyo247")


def sf_xl(root, queries: str = "queries_v1", radius: float = 25.0) -> PlaceSet:
    if queries not in SF_XL_QUERIES:
        raise ValueError(f"SF-XL queries must be one of {SF_XL_QUERIES}, got {queries!r}")
    return vg_places(root, "processed/test/database", f"processed/test/{queries}", radius, f"sf_xl:{queries}")


def nordland_sequences(root, length: int = 5, radius: float = 25.0) -> PlaceSet:
    """Filtered Nordland as sequences: frames ordered by the number in field [7], windows of consecutive
    frames, lax positives at `radius` (25 dummy metres = 10 frames; UniPR-3D's nordland_seq_2 uses 5)."""
    root = Path(root)
    sides = []
    for folder in ("images/test/database", "images/test/queries"):
        paths = list_images(root, folder)
        try:
            paths.sort(key=lambda p: int(name_fields(p)[7]))
        except ValueError as error:
            raise DatasetError(f"{root / folder}: a file name has no frame number in field [7] ({error})") from error
        numbers = [int(name_fields(p)[7]) for p in paths]
        windows = consecutive_windows([0] * len(paths), numbers, length)
        sides.append((paths, windows, utm_of(paths)))
    (db_paths, db_windows, db_xy), (q_paths, q_windows, q_xy) = sides
    return windows_to_places("nordland_seq", root, db_paths, db_windows, db_xy, q_paths, q_windows, q_xy, radius)


def windows_to_places(name, root, db_paths, db_windows, db_xy, q_paths, q_windows, q_xy, radius) -> PlaceSet:
    """A sequence set from frame windows; queries without positives are dropped (the sequence protocol)."""
    positives = lax_sequence_positives(db_windows, q_windows, db_xy, q_xy, radius)
    keep = [i for i, p in enumerate(positives) if p.size]
    return PlaceSet(name, Path(root), tuple(tuple(db_paths[r] for r in anchor_first(w)) for w in db_windows),
                    tuple(tuple(q_paths[r] for r in anchor_first(q_windows[i])) for i in keep),
                    tuple(positives[i] for i in keep))
