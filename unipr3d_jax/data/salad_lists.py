"""The evaluation lists SALAD ships (and UniPR-3D reuses), bundled in `unipr3d_jax/data/lists/`, so results are
comparable with the published numbers; plus the rules that regenerate them from the raw folders.

The lists hold image paths relative to each dataset's root; MSLS val's database list and the Pittsburgh ground
truth were too large to bundle and are rebuilt from the raw data (MSLS CSVs, Pittsburgh .mat).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unipr3d_jax.data.geometry import radius_positives
from unipr3d_jax.data.msls import VAL_CITIES, database_items
from unipr3d_jax.data.pittsburgh import read_db_struct
from unipr3d_jax.data.records import DatasetError, PlaceSet
from unipr3d_jax.data.safe_npy import load_npy

LISTS = Path(__file__).parent / "lists"
NORDLAND_STRIDE = 10  # query i is database frame 10 i, give or take one frame


def _list(folder: str, name: str) -> np.ndarray:
    return load_npy(LISTS / folder / name)


def _singles(paths) -> tuple[tuple[str], ...]:
    return tuple((str(p),) for p in paths)


def nordland(root, use_lists: bool = True) -> PlaceSet:
    """VPR-Bench Nordland (ref/ and query/ folders of %07d.jpg): positives are database frames 10i-1..10i+1."""
    root = Path(root)
    if use_lists:
        db, queries = _list("Nordland", "Nordland_dbImages.npy"), _list("Nordland", "Nordland_qImages.npy")
        positives = tuple(np.asarray(p, np.int64) for p in _list("Nordland", "Nordland_gt.npy"))
    else:
        db, queries = _sorted_images(root, "ref"), _sorted_images(root, "query")
        positives = tuple(nordland_positives(len(queries), len(db)))
    return PlaceSet("nordland", root, _singles(db), _singles(queries), positives)


def nordland_positives(num_queries: int, num_db: int) -> list[np.ndarray]:
    centres = NORDLAND_STRIDE * np.arange(num_queries)
    return [np.asarray([j for j in (c - 1, c, c + 1) if 0 <= j < num_db], np.int64) for c in centres]


def sped(root, use_lists: bool = True) -> PlaceSet:
    """VPR-Bench SPED: the single positive of query i is database image i."""
    root = Path(root)
    if use_lists:
        db, queries = _list("SPED", "SPED_dbImages.npy"), _list("SPED", "SPED_qImages.npy")
        gt = _list("SPED", "SPED_gt.npy")
    else:
        db, queries = _sorted_images(root, "ref"), _sorted_images(root, "query")
        gt = np.arange(len(queries))[:, None]
    return PlaceSet("sped", root, _singles(db), _singles(queries), tuple(np.asarray(row, np.int64) for row in gt))


def msls_val(root) -> PlaceSet:
    """MSLS val, single images: SALAD's 740 evaluated queries and their positives, over the database list
    regenerated from the raw CSVs (cph then sf, panoramas excluded)."""
    root = Path(root)
    database = database_items(root, VAL_CITIES, "train_val", length=1)
    queries = _list("msls_val", "msls_val_qImages.npy")[_list("msls_val", "msls_val_qIdx.npy")]
    positives = tuple(np.asarray(p, np.int64) for p in _list("msls_val", "msls_val_pIdx.npy"))
    return PlaceSet("msls_val", root, database, _singles(queries), positives)


def pitts30k_test(root, radius: float = 25.0) -> PlaceSet:
    """Pitts30k test in SALAD's list order, with positives within `radius` from datasets/pitts30k_test.mat."""
    root = Path(root)
    struct = read_db_struct(root / "datasets" / "pitts30k_test.mat")
    db = [str(p) for p in _list("Pittsburgh", "pitts30k_test_dbImages.npy")]
    queries = [str(p) for p in _list("Pittsburgh", "pitts30k_test_qImages.npy")]
    db_utm = dict(zip(struct["db"], struct["utm_db"]))
    q_utm = {f"queries_real/{p}": xy for p, xy in zip(struct["queries"], struct["utm_q"])}
    unknown = [p for p in db if p not in db_utm] + [p for p in queries if p not in q_utm]
    if unknown:
        raise DatasetError(f"{root}: {len(unknown)} listed image(s) are not in pitts30k_test.mat, e.g. {unknown[:3]}")
    positives = radius_positives([db_utm[p] for p in db], [q_utm[p] for p in queries], radius)
    return PlaceSet("pitts30k_test", root, _singles(db), _singles(queries), tuple(positives))


def _sorted_images(root: Path, folder: str) -> list[str]:
    directory = root / folder
    if not directory.is_dir():
        raise DatasetError(f"{directory}: missing")
    return sorted(p.relative_to(root).as_posix() for p in directory.glob("*.jpg"))
