"""Pittsburgh 30k / 250k from the NetVLAD release: images plus `datasets/<name>.mat` index structs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unipr3d_jax.data.geometry import radius_positives
from unipr3d_jax.data.records import DatasetError, PlaceSet, check_inside_root

SETS = ("pitts30k_train", "pitts30k_val", "pitts30k_test", "pitts250k_train", "pitts250k_val", "pitts250k_test")
_FIELDS = ("whichSet", "dbImage", "utmDb", "qImage", "utmQ", "numDb", "numQ", "posDistThr", "posDistSqThr",
           "nonTrivPosDistSqThr")


def read_db_struct(path: Path) -> dict:
    """The 10-field dbStruct: db image paths (relative to the root), query paths (relative to queries_real/),
    their UTM positions (N, 2) and the positive threshold."""
    from scipy.io import loadmat

    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    try:
        struct = loadmat(path)["dbStruct"].item()
    except (KeyError, ValueError, TypeError) as error:
        raise DatasetError(f"{path}: no readable 'dbStruct' ({error})") from error
    if len(struct) != len(_FIELDS):
        raise DatasetError(f"{path}: dbStruct has {len(struct)} fields, expected {len(_FIELDS)}: {_FIELDS}")
    fields = dict(zip(_FIELDS, struct))

    def field(key: str, convert):
        try:
            return convert(fields[key])
        except (ValueError, TypeError, IndexError) as error:
            raise DatasetError(f"{path}: dbStruct field {key!r} is malformed ({error})") from None

    def names(cell):
        return [str(np.ravel(entry)[0]) for entry in np.ravel(cell)]

    def utm(cell):
        xy = np.asarray(cell, np.float64)
        if xy.ndim != 2 or xy.shape[0] != 2 or not np.isfinite(xy).all():
            raise ValueError(f"expected 2 x N finite eastings and northings, got shape {xy.shape}")
        return xy.T

    def threshold(cell):
        radius = float(np.ravel(cell)[0])
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"expected a positive distance, got {radius}")
        return radius

    out = {"db": field("dbImage", names), "utm_db": field("utmDb", utm), "queries": field("qImage", names),
           "utm_q": field("utmQ", utm), "radius": field("posDistThr", threshold)}
    for key, prefix in (("db", ""), ("queries", "queries_real/")):
        for row, name in enumerate(out[key]):
            check_inside_root(prefix + name, f"{path} ({'dbImage' if key == 'db' else 'qImage'})", row)
    if len(out["db"]) != len(out["utm_db"]) or len(out["queries"]) != len(out["utm_q"]):
        raise DatasetError(f"{path}: image and UTM counts differ")
    return out


def pittsburgh(root, name: str = "pitts30k_test", radius: float | None = None) -> PlaceSet:
    """Database within `radius` (default the struct's posDistThr, 25 m) of each query; every query is kept."""
    if name not in SETS:
        raise ValueError(f"name must be one of {SETS}, got {name!r}")
    root = Path(root)
    struct = read_db_struct(root / "datasets" / f"{name}.mat")
    positives = radius_positives(struct["utm_db"], struct["utm_q"], struct["radius"] if radius is None else radius)
    return PlaceSet(name, root, tuple((p,) for p in struct["db"]),
                    tuple((f"queries_real/{p}",) for p in struct["queries"]), tuple(positives))
