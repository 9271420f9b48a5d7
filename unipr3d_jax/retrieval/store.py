"""Descriptor files written as they are described: memory-mapped `.npy` stores of known final size."""

from __future__ import annotations

import mmap
import os
from pathlib import Path

import numpy as np

STORE_DTYPES = (np.dtype(np.float32), np.dtype(np.float16))


class DescriptorStore:
    """Descriptors appended batch by batch into a memory-mapped `.npy` file of known final size; with `resumed`
    rows, the file an earlier run left is continued after them (its shape and dtype must be these)."""

    def __init__(self, path: str | os.PathLike, count: int, dim: int, dtype=np.float32, resumed: int = 0):
        if np.dtype(dtype) not in STORE_DTYPES:
            raise ValueError(f"{path}: descriptors are stored as float32 or float16, not {np.dtype(dtype)} (an "
                             "integer type would round every value to 0)")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resumed:
            self.array = np.lib.format.open_memmap(self.path, mode="r+")
            if self.array.shape != (count, dim) or self.array.dtype != np.dtype(dtype):
                raise ValueError(f"{path}: holds {self.array.shape} {self.array.dtype} descriptors, not the "
                                 f"({count}, {dim}) {np.dtype(dtype)} its progress record describes")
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
        self.filled = end

    def close(self) -> np.ndarray:
        """Flushes and returns a read-only memory map of the finished file."""
        if self.filled != len(self.array):
            raise ValueError(f"{self.path}: {self.filled} of {len(self.array)} rows written")
        self.array.flush()
        del self.array
        return np.load(self.path, mmap_mode="r")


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
