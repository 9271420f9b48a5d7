"""Approximate nearest-neighbour indexes (faiss IVF-Flat, IVF-PQ, HNSW) over a descriptor database, saved as one
versioned safetensors file that holds the serialised index and the parameters it was built with.

Distances are squared L2, as exact search gives them; recall against exact search is the price (measured in
benchmarks/approximate_search.py). Published protocols search exactly: exact stays the default everywhere.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import numpy as np

from unipr3d_jax.cli import first_line
from unipr3d_jax.locations import atomic_write, local_file, location
from unipr3d_jax.retrieval.store import read_chunks

INDEX_KINDS = ("exact", "ivf_flat", "ivf_pq", "hnsw")
IVF_KINDS = ("ivf_flat", "ivf_pq")
FORMAT = "unipr3d-approximate-index"
FORMAT_VERSION = 2  # 2: the index bytes' sha256 in the header


@dataclasses.dataclass(frozen=True)
class IndexSettings:
    """How an index is built (kind, nlist, pq_m, pq_bits, hnsw_m, ef_construction, train_size) and searched
    (nprobe: IVF cells visited per query; ef_search: HNSW's candidate list)."""

    kind: str = "exact"
    nlist: int = 1024  # IVF cells; faiss wants about 39 training rows per cell or more
    pq_m: int = 64  # IVF-PQ sub-quantizers: pq_m * pq_bits / 8 bytes per database row
    pq_bits: int = 8
    hnsw_m: int = 32  # HNSW neighbours per node
    ef_construction: int = 40  # faiss's own default: build time grows with it
    train_size: int = 100_000  # database rows (evenly spaced) that train the IVF quantizers
    nprobe: int = 16
    ef_search: int = 128

    def problems(self, dim: int | None = None) -> list[str]:
        """What is wrong with these settings (for vectors of `dim` values where given), each naming its key."""
        if self.kind not in INDEX_KINDS:
            return [f"kind: must be one of {INDEX_KINDS}, got {self.kind!r}"]
        found = [f"{key}: must be a positive integer, got {getattr(self, key)!r}"
                 for key in ("nlist", "pq_m", "pq_bits", "hnsw_m", "ef_construction", "train_size", "nprobe",
                             "ef_search")
                 if isinstance(getattr(self, key), bool) or not isinstance(getattr(self, key), int)
                 or getattr(self, key) < 1]
        if self.kind == "ivf_pq" and not found and dim is not None and dim % self.pq_m:
            found.append(f"pq_m: must divide the descriptor dimension {dim}, got {self.pq_m}")
        if self.kind == "ivf_pq" and not found and self.pq_bits > 16:
            found.append(f"pq_bits: at most 16, got {self.pq_bits}")
        return found

    def build_settings(self) -> dict:
        """The settings an index's content depends on (nprobe and ef_search apply at query time)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in ("nprobe", "ef_search")}

    def factory(self) -> str:
        # "np": no polysemous training, which faiss's factory turns on for PQ (for Hamming filtering, unused here)
        # and which costs seconds even on small samples.
        return {"ivf_flat": f"IVF{self.nlist},Flat", "ivf_pq": f"IVF{self.nlist},PQ{self.pq_m}x{self.pq_bits}np",
                "hnsw": f"HNSW{self.hnsw_m},Flat"}[self.kind]


def _check_training_rows(rows: int, settings: IndexSettings) -> None:
    if rows < settings.nlist:
        raise ValueError(f"index settings: nlist={settings.nlist} IVF cells need at least as many training rows; "
                         f"there are {rows} (train_size {settings.train_size}): lower nlist")
    if settings.kind == "ivf_pq" and rows < 2 ** settings.pq_bits:
        raise ValueError(f"index settings: pq_bits={settings.pq_bits} codes need at least {2 ** settings.pq_bits} "
                         f"training rows; there are {rows}: lower pq_bits")


def _faiss():
    try:
        import faiss
    except ImportError:
        raise ValueError("approximate indexes need the faiss package: pip install 'unipr3d-jax[faiss]' "
                         "(faiss-cpu), or faiss-gpu") from None
    return faiss


class ApproximateIndex:
    """A faiss index over database rows 0..N-1 and the settings it was built with."""

    def __init__(self, index, settings: IndexSettings):
        self.index, self.settings = index, settings

    @classmethod
    def build(cls, database, settings: IndexSettings, chunk_size: int = 65536, train=None) -> "ApproximateIndex":
        """Trains the index (IVF kinds) on `train` (rows like the database's, e.g. a training set's) or else on
        `train_size` evenly spaced database rows, and adds every database row, chunk by chunk."""
        faiss = _faiss()
        count, dim = database.shape
        problems = settings.problems(dim)
        if settings.kind == "exact":
            problems.append("kind: 'exact' needs no index (use retrieval.search)")
        if problems:
            raise ValueError("index settings: " + "; ".join(problems))
        index = faiss.index_factory(dim, settings.factory())
        if settings.kind not in IVF_KINDS:
            index.hnsw.efConstruction = settings.ef_construction
        else:
            if train is None:
                train = database[np.unique(np.linspace(0, count - 1, min(count, settings.train_size)).astype(np.int64))]
            _check_training_rows(len(train), settings)
            index.train(np.ascontiguousarray(train, np.float32))
        for _, rows in read_chunks(database, chunk_size):
            index.add(np.ascontiguousarray(rows, np.float32))
        return cls(index, settings)

    @property
    def rows(self) -> int:
        return int(self.index.ntotal)

    def search(self, queries, k: int, nprobe: int | None = None, ef_search: int | None = None):
        """(distances, indices), each (queries, k), nearest first, visiting `nprobe` cells (IVF) or keeping
        `ef_search` candidates (HNSW); defaults from the settings. Refuses a result with fewer than k neighbours
        for some query (IVF with few cells visited), which would otherwise hold -1s."""
        faiss = _faiss()
        if not isinstance(k, (int, np.integer)) or not 0 < k <= self.rows:
            raise ValueError(f"k must be in 1..{self.rows} (the index's rows), got {k!r}")
        queries = np.ascontiguousarray(queries, np.float32)
        if queries.ndim != 2 or queries.shape[1] != self.index.d:
            raise ValueError(f"query dimension {queries.shape[-1]} differs from the index's {self.index.d}")
        if self.settings.kind == "hnsw":
            self.index.hnsw.efSearch = max(ef_search or self.settings.ef_search, k)
        else:
            faiss.extract_index_ivf(self.index).nprobe = nprobe or self.settings.nprobe
        distances, indices = self.index.search(queries, k)
        short = int((indices < 0).any(axis=1).sum())
        if short:
            remedy = "raise ef_search" if self.settings.kind == "hnsw" else (
                f"raise nprobe (it visited {nprobe or self.settings.nprobe} of {self.settings.nlist} cells) or lower "
                "nlist")
            raise ValueError(f"{self.settings.kind} index: {short} of {len(queries)} queries found fewer than k={k} "
                             f"neighbours; {remedy}")
        return distances, indices.astype(np.int64)

    def bytes_per_row(self) -> float:
        """Serialised index size per database row (codes, ids, graph links and the quantizers, shared)."""
        return len(_faiss().serialize_index(self.index)) / max(self.rows, 1)

    def save(self, path: str | os.PathLike) -> None:
        """Writes the index and its build settings atomically (`locations.atomic_write`)."""
        from safetensors.numpy import save

        path = location(path, "approximate index")
        serialised = _faiss().serialize_index(self.index)
        metadata = {"format": FORMAT, "format_version": str(FORMAT_VERSION),
                    "settings": json.dumps(dataclasses.asdict(self.settings)), "rows": str(self.rows),
                    "index_sha256": hashlib.sha256(serialised.tobytes()).hexdigest()}
        atomic_write(path, lambda f: f.write(save({"index": serialised}, metadata=metadata)))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ApproximateIndex":
        from safetensors import SafetensorError, safe_open

        faiss, path = _faiss(), location(path, "approximate index")
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no index file there")
        try:
            with local_file(path) as local, safe_open(str(local), framework="numpy") as f:
                metadata = f.metadata() or {}
                serialised = f.get_tensor("index") if "index" in f.keys() else None
        except SafetensorError as error:
            raise ValueError(f"{path}: not an approximate index file ({error})") from None
        if metadata.get("format") != FORMAT or serialised is None:
            raise ValueError(f"{path}: not an approximate index file (format {metadata.get('format')!r})")
        if metadata.get("format_version") != str(FORMAT_VERSION):
            raise ValueError(f"{path}: index format version {metadata.get('format_version')}, this version reads "
                             f"{FORMAT_VERSION}; build the index again")
        if hashlib.sha256(serialised.tobytes()).hexdigest() != metadata.get("index_sha256"):
            raise ValueError(f"{path}: a damaged approximate index file (its bytes differ from the sha256 recorded "
                             "when it was built); build the index again")
        try:
            settings = IndexSettings(**json.loads(metadata["settings"]))
            index = faiss.deserialize_index(serialised)
        except (RuntimeError, ValueError, TypeError, KeyError) as error:  # faiss raises RuntimeError on bad bytes
            raise ValueError(f"{path}: a damaged approximate index file ({first_line(error)}); build the index "
                             "again") from None
        if index.ntotal != int(metadata.get("rows", index.ntotal)):
            raise ValueError(f"{path}: holds {index.ntotal} rows where its header says {metadata['rows']}; build "
                             "the index again")
        return cls(index, settings)
