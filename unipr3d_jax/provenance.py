"""What a stored result was computed from, recorded as what it is rather than by name: input files by path, size and
modification time (in a bucket: size and the object's generation), an ordered list of items by its digest, a model
by its weights, a small file by its bytes.

A file's identity is one `stat` (no read): about 9 s per million images on a local disk here, more on a network
mount (benchmarks/provenance.py). An edit that keeps a file's size and its modification time to the nanosecond is
not seen.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Iterable, Sequence

import numpy as np

from unipr3d_jax.locations import file_identity, location, under

READ_CHUNK = 1 << 24


def items_digest(items: Iterable[Sequence[str]]) -> str:
    """sha256 of the ordered items (each a sequence of file names)."""
    return hashlib.sha256(json.dumps([list(item) for item in items]).encode()).hexdigest()


def files_digest(items: Iterable[Sequence[str]], root: str | os.PathLike = "") -> str:
    """sha256 of the size and modification time (ns) of every distinct file the items name (under `root`), in the
    order first named. A missing file raises FileNotFoundError naming it."""
    digest, seen = hashlib.sha256(), set()
    for item in items:
        for name in item:
            if name in seen:
                continue
            seen.add(name)
            identity = file_identity(under(root, name))
            digest.update(f"{name}\0{identity}\n".encode())
    return digest.hexdigest()


def weights_fingerprint(variables) -> str:
    """sha256 of every array of a variables tree: its key path, dtype, shape and bytes (as stored, before any
    compute dtype). About 3 s for VGGT-1B's 1.26 G parameters on one core here."""
    import jax

    digest = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(variables)[0]:
        array = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{jax.tree_util.keystr(path)}\0{array.dtype.str}\0{array.shape}\n".encode())
        digest.update(array.view(np.uint8).reshape(-1) if array.size else b"")
    return digest.hexdigest()


def content_digest(path: str | os.PathLike, digest=None) -> str:
    """The hex digest (sha256 unless another hashlib object is given) of a file's bytes, read in 16 MiB chunks."""
    digest = hashlib.sha256() if digest is None else digest
    with location(path, "file").open("rb") as f:
        while chunk := f.read(READ_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()
