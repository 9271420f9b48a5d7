"""Descriptor files written as they are described: memory-mapped `.npy` stores of known final size, or in a bucket
(where an object cannot grow) a folder of chunks, one object per flush."""

from __future__ import annotations

import hashlib
import mmap
import os
from pathlib import Path

import numpy as np

from unipr3d_jax.locations import atomic_write, is_bucket, location

STORE_DTYPES = (np.dtype(np.float32), np.dtype(np.float16))
CHUNKS_SUFFIX = ".chunks"


def open_store(path, count: int, dim: int, dtype=np.float32, resumed: int = 0, digest=None):
    """The store at `path` (see DescriptorStore; in a bucket, ChunkedStore)."""
    path = location(path, "store")
    kind = ChunkedStore if is_bucket(path) else DescriptorStore
    return kind(path, count, dim, dtype, resumed, digest)


def _check_dtype(path, dtype) -> None:
    if np.dtype(dtype) not in STORE_DTYPES:
        raise ValueError(f"{path}: descriptors are stored as float32 or float16, not {np.dtype(dtype)} (an "
                         "integer type would round every value to 0)")


class DescriptorStore:
    """Descriptors appended batch by batch into a memory-mapped `.npy` file of known final size; with `resumed`
    rows, the file an earlier run left is continued after them (its shape and dtype must be these, and its size
    exactly what its header declares: opening a shorter file for update would pad it with zeros). `digest` (a
    hashlib object) is updated with the stored bytes of every row appended."""

    def __init__(self, path: str | os.PathLike, count: int, dim: int, dtype=np.float32, resumed: int = 0,
                 digest=None):
        _check_dtype(path, dtype)
        self.path, self.digest = Path(path), digest
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resumed:
            shape, stored_dtype, _ = store_layout(self.path)
            if shape != (count, dim) or stored_dtype != np.dtype(dtype):
                raise ValueError(f"{path}: holds {shape} {stored_dtype} descriptors, not the "
                                 f"({count}, {dim}) {np.dtype(dtype)} its progress record describes")
            self.array = np.lib.format.open_memmap(self.path, mode="r+")
        else:
            self.array = np.lib.format.open_memmap(self.path, mode="w+", dtype=np.dtype(dtype), shape=(count, dim))
        self.filled = resumed

    def flush(self) -> None:
        self.array.flush()

    def append(self, rows: np.ndarray) -> None:
        end = self.filled + len(rows)
        if end > len(self.array):
            raise ValueError(f"{self.path}: {end} rows exceed the declared {len(self.array)}")
        self.array[self.filled:end] = rows
        if self.digest is not None:
            self.digest.update(self.array[self.filled:end].tobytes())
        self.filled = end

    def close(self) -> np.ndarray:
        """Flushes and returns a read-only memory map of the finished file."""
        if self.filled != len(self.array):
            raise ValueError(f"{self.path}: {self.filled} of {len(self.array)} rows written")
        self.array.flush()
        del self.array
        return np.load(self.path, mmap_mode="r")


class ChunkedStore:
    """A store in a bucket: the rows of each flush written once, as the object `<store>.chunks/<first row>.npy`;
    the pass's progress record says how many rows count. Resumed after `resumed` rows, it keeps the chunks before
    them (which must end exactly there) and removes later ones (written after the last record); new, it removes
    every chunk an earlier pass left."""

    def __init__(self, path, count: int, dim: int, dtype=np.float32, resumed: int = 0, digest=None):
        _check_dtype(path, dtype)
        self.path, self.count, self.dim, self.dtype, self.digest = path, count, dim, np.dtype(dtype), digest
        for start, chunk in _chunks(path):
            if start >= resumed:
                chunk.unlink(missing_ok=True)
        if resumed:
            rows = _read_chunks(path, resumed)
            if rows.shape[1] != dim or rows.dtype != self.dtype:
                raise ValueError(f"{path}: holds {rows.shape[1]}-dimensional {rows.dtype} descriptors, not the "
                                 f"{dim}-dimensional {self.dtype} ones its progress record describes")
        self.filled = self._flushed = resumed
        self._unflushed: list[np.ndarray] = []

    def append(self, rows: np.ndarray) -> None:
        end = self.filled + len(rows)
        if end > self.count:
            raise ValueError(f"{self.path}: {end} rows exceed the declared {self.count}")
        stored = np.ascontiguousarray(rows, self.dtype)
        self._unflushed.append(stored)
        if self.digest is not None:
            self.digest.update(stored.tobytes())
        self.filled = end

    def flush(self) -> None:
        if not self._unflushed:
            return
        rows = np.concatenate(self._unflushed)
        atomic_write(_chunk_folder(self.path) / f"{self._flushed:012d}.npy", lambda f: np.save(f, rows))
        self._flushed, self._unflushed = self.filled, []

    def close(self) -> np.ndarray:
        """Flushes and returns every row, read back whole."""
        if self.filled != self.count:
            raise ValueError(f"{self.path}: {self.filled} of {self.count} rows written")
        self.flush()
        return _read_chunks(self.path, self.count)


def _chunk_folder(path):
    return path.with_name(path.name + CHUNKS_SUFFIX)


def _chunks(path) -> list:
    """(first row, object) of each chunk of a bucket store, in order."""
    folder = _chunk_folder(path)
    found = [(int(p.stem), p) for p in folder.glob("*.npy") if p.stem.isdigit()] if folder.exists() else []
    return sorted(found, key=lambda chunk: chunk[0])


def _read_chunks(path, rows: int) -> np.ndarray:
    """The first `rows` rows of a bucket store; ValueError naming it where its chunks do not hold exactly them."""
    parts, end = [], 0
    for start, chunk in _chunks(path):
        if end >= rows:
            break
        if start != end:
            raise ValueError(f"{path}: its chunks skip rows {end} to {start} (a chunk was removed)")
        with chunk.open("rb") as f:
            parts.append(np.load(f))
        if parts[-1].ndim != 2:
            raise ValueError(f"{chunk}: not a chunk of descriptor rows (shape {parts[-1].shape})")
        end += len(parts[-1])
    if end != rows:
        raise ValueError(f"{path}: its chunks hold {end} rows, not the {rows} its record counts")
    return np.concatenate(parts) if parts else np.zeros((0, 0), np.float32)


def store_exists(path) -> bool:
    """Whether a store (a local file, or a bucket store's chunks) is at `path`."""
    return bool(_chunks(path)) if is_bucket(path) else Path(path).is_file()


def remove_store(path) -> None:
    if is_bucket(path):
        for _, chunk in _chunks(path):
            chunk.unlink(missing_ok=True)
    else:
        Path(path).unlink(missing_ok=True)


def store_layout(path: Path) -> tuple[tuple, np.dtype, int]:
    """(shape, dtype, offset of the first row) of a `.npy` store whose size is exactly what its header declares;
    ValueError naming the file otherwise."""
    try:
        with open(path, "rb") as f:
            read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                           (2, 0): np.lib.format.read_array_header_2_0}[np.lib.format.read_magic(f)]
            shape, fortran, dtype = read_header(f)
            offset = f.tell()
    except (OSError, ValueError, KeyError) as error:
        raise ValueError(f"{path}: not a readable descriptor store ({error})") from None
    expected = offset + int(np.prod(shape)) * dtype.itemsize
    size = path.stat().st_size
    if fortran or len(shape) != 2 or size != expected:
        raise ValueError(f"{path}: {size} bytes where its header declares a {shape} {dtype} store of {expected} "
                         "bytes (the file was cut short, extended or replaced)")
    return shape, dtype, offset


def prefix_digest(path: Path, rows: int):
    """The sha256 object of the store's first `rows` rows (as `DescriptorStore` digests them), read in 16 MiB
    pieces; ValueError naming the file where it holds fewer rows or is not exactly its declared size."""
    if is_bucket(path):
        digest = hashlib.sha256()
        digest.update(_read_chunks(path, rows).tobytes())
        return digest
    shape, dtype, offset = store_layout(path)
    if rows > shape[0]:
        raise ValueError(f"{path}: holds {shape[0]} rows, fewer than the {rows} its record counts")
    digest, left = hashlib.sha256(), rows * shape[1] * dtype.itemsize
    with open(path, "rb") as f:
        f.seek(offset)
        while left:
            left -= len(piece := f.read(min(left, 1 << 24)))
            if not piece:
                raise ValueError(f"{path}: ends before its {rows} rows")
            digest.update(piece)
    return digest


def read_chunks(database, chunk_size: int):
    """(start, rows) over the database. A memory-mapped file is read with plain reads instead of through the
    mapping, so the pages already searched do not accumulate in the process's memory."""
    # Only a whole mapping: a slice of a memmap keeps its parent's `offset`, which would misplace the reads.
    if isinstance(database, np.memmap) and isinstance(database.base, mmap.mmap) and database.flags.c_contiguous:
        row_bytes = database.dtype.itemsize * database.shape[1]
        with open(database.filename, "rb") as f:
            for start in range(0, len(database), chunk_size):
                count = min(chunk_size, len(database) - start)
                f.seek(database.offset + start * row_bytes)
                rows = np.fromfile(f, database.dtype, count * database.shape[1]).reshape(count, -1)
                yield start, rows
        return
    for start in range(0, len(database), chunk_size):
        yield start, np.asarray(database[start:start + chunk_size])
