"""Oxford RobotCar sequences in the SeqVLAD / CaseVPR layout.

    <split_root>/{database,queries}/<traversal>/@northing@easting@date@frame@timestamp@.jpg

Windows of consecutive frame numbers within each traversal folder; lax positives at 2 m (UniPR-3D's default)
or 25 m.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unipr3d_jax.data.records import DatasetError, PlaceSet
from unipr3d_jax.data.sequences import consecutive_windows
from unipr3d_jax.data.vg_format import IMAGE_SUFFIXES, windows_to_places


def _fields(path: Path) -> list[str]:
    fields = path.name.split("@")
    if len(fields) != 7:
        raise DatasetError(f"{path}: expected a name @northing@easting@date@frame@timestamp@.jpg")
    return fields


def _side(root: Path, side: str, length: int):
    directory = root / side
    traversals = sorted(p for p in directory.iterdir() if p.is_dir()) if directory.is_dir() else []
    if not traversals:
        raise DatasetError(f"{directory}: expected one folder per traversal")
    paths, windows, xy = [], [], []
    for traversal in traversals:
        files = [p for p in traversal.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
        try:
            files.sort(key=lambda p: int(_fields(p)[4]))
            frames = [int(_fields(p)[4]) for p in files]
            xy += [[float(_fields(p)[2]), float(_fields(p)[1])] for p in files]  # (easting, northing)
        except ValueError as error:
            raise DatasetError(f"{traversal}: a file name has a non-numeric field ({error})") from error
        offset = len(paths)
        windows += [[offset + r for r in w] for w in consecutive_windows([0] * len(files), frames, length)]
        paths += [p.relative_to(root).as_posix() for p in files]
    return paths, windows, np.asarray(xy, np.float64).reshape(-1, 2)


def robotcar_sequences(split_root, length: int = 5, radius: float = 2.0) -> PlaceSet:
    root = Path(split_root)
    db, q = _side(root, "database", length), _side(root, "queries", length)
    return windows_to_places(f"robotcar_{radius:g}m", root, *db, *q, radius)
