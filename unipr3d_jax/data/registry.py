"""Every evaluation set by name: where it lives under the data root, which reader builds it, its positive rule, and
whether its items are sequences. `eval.py`, the training settings (validation) and the table in docs/evaluation.md
draw from here.

The bundled SALAD lists make Nordland, SPED and MSLS val's queries available without images when descriptors are
given.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from unipr3d_jax.data import msls, pittsburgh, robotcar, salad_lists, vg_format
from unipr3d_jax.data.records import PlaceSet


@dataclasses.dataclass(frozen=True)
class EvaluationSet:
    folder: str  # under the data root
    read: Callable[[Path, int], PlaceSet]  # (dataset folder, sequence length) -> PlaceSet
    positives: str  # the ground-truth rule, as docs/evaluation.md states it
    sequences: bool = False  # items are windows of `sequence_length` frames


def _sf_xl(queries: str) -> EvaluationSet:
    return EvaluationSet("sf_xl", lambda root, _: vg_format.sf_xl(root, queries), "25 m from the \"@\" file names")


def _robotcar(split: int, radius: float) -> EvaluationSet:
    return EvaluationSet(f"robotcar/{split}", lambda root, length: robotcar.robotcar_sequences(root, length, radius),
                         f"lax, {radius:g} m", sequences=True)


DATASETS: dict[str, EvaluationSet] = {
    "msls_val": EvaluationSet("msls", lambda root, _: salad_lists.msls_val(root),
                              "SALAD's 740 queries and positives (bundled lists)"),
    "msls_challenge": EvaluationSet("msls", lambda root, _: msls.msls_places(root, msls.TEST_CITIES, split="test"),
                                    "hidden (submission file)"),
    "msls_val_seq": EvaluationSet("msls", lambda root, length: msls.msls_places(root, msls.VAL_CITIES, length=length),
                                  "lax, 25 m", sequences=True),
    "pitts30k_test": EvaluationSet("pittsburgh", lambda root, _: salad_lists.pitts30k_test(root), "25 m (UTM)"),
    "pitts250k_test": EvaluationSet("pittsburgh", lambda root, _: pittsburgh.pittsburgh(root, "pitts250k_test"),
                                    "25 m (UTM)"),
    "nordland": EvaluationSet("nordland", lambda root, _: salad_lists.nordland(root),
                              "SALAD's lists (bundled): frames 10i +- 1"),
    "sped": EvaluationSet("sped", lambda root, _: salad_lists.sped(root), "SALAD's lists (bundled): same index"),
    "tokyo247": EvaluationSet("tokyo247", lambda root, _: vg_format.tokyo247(root), "25 m from the \"@\" file names"),
    **{"sfxl_" + q.removeprefix("queries_"): _sf_xl(q) for q in vg_format.SF_XL_QUERIES},
    "nordland_seq": EvaluationSet("nordland_filtered", lambda root, length: vg_format.nordland_sequences(root, length),
                                  "lax, 25 dummy metres (10 frames)", sequences=True),
    **{f"oxford{split}{suffix}": _robotcar(split, radius) for split in (1, 2)
       for suffix, radius in (("", 2.0), ("_25m", 25.0))},
}
SEQUENCE_DATASETS = frozenset(name for name, spec in DATASETS.items() if spec.sequences)


def dataset_folder(name: str, data_root) -> Path:
    return Path(data_root) / _spec(name).folder


def load_dataset(name: str, data_root, sequence_length: int = 5) -> PlaceSet:
    """The evaluation set `name` under `data_root`, with its own positive rule and threshold."""
    return _spec(name).read(dataset_folder(name, data_root), sequence_length)


def _spec(name: str) -> EvaluationSet:
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; choose from {', '.join(sorted(DATASETS))}")
    return DATASETS[name]
