"""Pittsburgh 30k / 250k from the NetVLAD release: images plus `datasets/<name>.mat` index structs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unipr3d_jax.data.geometry import radius_positives
from unipr3d_jax.data.records import DatasetError, PlaceSet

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

    def names(cell):
        return [str(np.ravel(entry)[0]) for entry in np.ravel(cell)]

    out = {"db": names(fields["dbImage"]), "utm_db": np.asarray(fields["utmDb"], np.float64).T,
           "queries": names(fields["qImage"]), "utm_q": np.asarray(fields["utmQ"], np.float64).T,
           "radius": float(np.ravel(fields["posDistThr"])[0])}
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
