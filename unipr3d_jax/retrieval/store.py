"""Descriptor files written as they are described: memory-mapped `.npy` stores of known final size."""

from __future__ import annotations

import hashlib
import mmap
import os
from pathlib import Path

import numpy as np

STORE_DTYPES = (np.dtype(np.float32), np.dtype(np.float16))


class DescriptorStore:
    """Descriptors appended batch by batch into a memory-mapped `.npy` file of known final size; with `resumed`
    rows, the file an earlier run left is continued after them (its shape and dtype must be these, and its size
    exactly what its header declares: opening a shorter file for update would pad it with zeros). `digest` (a
    hashlib object) is updated with the stored bytes of every row appended."""

    def __init__(self, path: str | os.PathLike, count: int, dim: int, dtype=np.float32, resumed: int = 0,
                 digest=None):
        if np.dtype(dtype) not in STORE_DTYPES:
            raise ValueError(f"{path}: descriptors are stored as float32 or float16, not {np.dtype(dtype)} (an "
                             "integer type would round every value to 0)")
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
