"""Reading `.npy` files, including pickled object arrays, without general unpickling.

The SALAD ground-truth lists are numpy object arrays of int64 arrays, which numpy stores as a pickle. A pickle can
run arbitrary code, so it is read with an unpickler that resolves nothing but numpy's own array reconstruction.
"""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path

import numpy as np
from numpy.lib import format as npy_format

from unipr3d_jax.data.records import DatasetError

_ALLOWED = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
            ("numpy", "ndarray"), ("numpy", "dtype")}


class _ArraysOnly(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) not in _ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only numpy arrays are allowed")
        return getattr(np._core.multiarray if name == "_reconstruct" else np, name)


def load_npy(path: str | os.PathLike) -> np.ndarray:
    """A numeric, string or object array; object arrays may hold only numpy arrays (checked after loading)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            version = npy_format.read_magic(f)
            read_header = npy_format.read_array_header_1_0 if version == (1, 0) else npy_format.read_array_header_2_0
            _, _, dtype = read_header(f)
            if not dtype.hasobject:
                f.seek(0)
                return np.load(f, allow_pickle=False)
            array = _ArraysOnly(io.BytesIO(f.read())).load()
    except (pickle.UnpicklingError, ValueError, EOFError, OSError) as error:
        raise DatasetError(f"{path}: not a readable list file ({error})") from error
    if not isinstance(array, np.ndarray) or not all(isinstance(x, np.ndarray) for x in array.ravel()):
        raise DatasetError(f"{path}: expected an object array of numpy arrays")
    return array
