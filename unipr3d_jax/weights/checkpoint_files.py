"""Reading PyTorch checkpoints as untrusted data: safetensors without torch, `.pt` pickles only through
`torch.load(weights_only=True)`, one tensor at a time."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np

SAFETENSORS_SUFFIXES = (".safetensors",)
TORCH_SUFFIXES = (".pt", ".pth", ".bin", ".ckpt")
WRAPPER_KEYS = ("state_dict", "model")  # a state dict may be nested under one of these


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read as the expected tensors."""


class TensorSource:
    """Named tensors of one checkpoint file: shapes are known up front, values are read on demand.

    The file stays memory-mapped until `close()` (or the end of a `with` block), which releases its pages.
    `metadata` holds a checkpoint's plain-data entries beside the tensors (a Lightning checkpoint's
    `hyper_parameters`, safetensors' header metadata).
    """

    def __init__(self, path: Path, fmt: str, shapes: dict[str, tuple[int, ...]], dtypes: dict[str, str], opened,
                 getter, metadata: dict | None = None):
        self.path, self.format, self.shapes, self.dtypes = path, fmt, shapes, dtypes
        self.metadata = metadata or {}
        self._opened, self._getter = opened, getter
        self._stored_key = {k: k for k in shapes}

    def get(self, key: str) -> np.ndarray:
        """The tensor as a float32 numpy array that owns its memory (never a view of the file's memory map)."""
        if self._opened is None:
            raise CheckpointError(f"{self.path}: read after close()")
        return self._getter(self._opened, self._stored_key[key])

    def strip_common_prefix(self, prefix: str) -> bool:
        """Drops `prefix` from every key if every key has it (Lightning stores the model under "model.")."""
        if not self.shapes or not all(k.startswith(prefix) for k in self.shapes):
            return False
        self._stored_key = {k.removeprefix(prefix): stored for k, stored in self._stored_key.items()}
        self.shapes = {k.removeprefix(prefix): v for k, v in self.shapes.items()}
        self.dtypes = {k.removeprefix(prefix): v for k, v in self.dtypes.items()}
        return True

    def close(self) -> None:
        self._opened = None

    def __enter__(self) -> TensorSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_checkpoint(path: str | os.PathLike) -> TensorSource:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if path.suffix in SAFETENSORS_SUFFIXES:
        return _open_safetensors(path)
    if path.suffix in TORCH_SUFFIXES:
        return _open_torch(path)
    raise CheckpointError(f"{path}: unknown checkpoint type {path.suffix!r}; expected one of "
                          f"{SAFETENSORS_SUFFIXES + TORCH_SUFFIXES}")


def _open_safetensors(path: Path) -> TensorSource:
    from safetensors import safe_open

    try:
        handle = safe_open(os.fspath(path), framework="numpy")
        keys = list(handle.keys())
        slices = {k: handle.get_slice(k) for k in keys}
    except Exception as error:  # safetensors raises its own error types for a corrupt header
        raise CheckpointError(f"{path}: not a readable safetensors file ({error})") from error
    shapes = {k: tuple(s.get_shape()) for k, s in slices.items()}
    dtypes = {k: str(s.get_dtype()) for k, s in slices.items()}
    bfloat16 = _bfloat16_layout(path) if "BF16" in dtypes.values() else {}

    def get(opened, key: str) -> np.ndarray:
        if key in bfloat16:
            return _read_bfloat16(path, *bfloat16[key])
        if dtypes[key] not in ("F32", "F16", "F64"):
            raise CheckpointError(f"{path}: tensor {key!r} has dtype {dtypes[key]}; expected a floating-point "
                                  "checkpoint (F32, F16, BF16 or F64)")
        return np.asarray(opened.get_tensor(key), dtype=np.float32)

    return TensorSource(path, "safetensors", shapes, dtypes, handle, get, handle.metadata())


def _bfloat16_layout(path: Path) -> dict[str, tuple[int, int, tuple[int, ...]]]:
    """Key -> (byte offset, element count, shape) of every BF16 tensor, from the file's header (read once)."""
    with open(path, "rb") as f:
        header_size = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(header_size))
    return {key: (8 + header_size + entry["data_offsets"][0],
                  (entry["data_offsets"][1] - entry["data_offsets"][0]) // 2, tuple(entry["shape"]))
            for key, entry in header.items() if key != "__metadata__" and entry["dtype"] == "BF16"}


def _read_bfloat16(path: Path, offset: int, count: int, shape: tuple[int, ...]) -> np.ndarray:
    """A BF16 tensor as float32 (exactly: bfloat16 is the top half of a float32), read from the file's own layout,
    since numpy, and so safetensors' numpy reader, has no bfloat16."""
    raw = np.fromfile(path, dtype="<u2", count=count, offset=offset)
    return (raw.astype(np.uint32) << 16).view(np.float32).reshape(shape)


def _open_torch(path: Path) -> TensorSource:
    try:
        import torch
    except ImportError as error:
        raise CheckpointError(f"{path}: reading PyTorch pickles needs torch (pip install 'unipr3d-jax[torch]'), "
                              "or convert the file to .safetensors") from error
    try:
        obj = torch.load(os.fspath(path), map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError as error:
        raise CheckpointError(
            f"{path}: refused to load: the pickle asks for objects beyond tensors and plain containers, which could "
            f"run arbitrary code. Only weights-only checkpoints are read; convert it to .safetensors in a trusted "
            f"environment. ({str(error).splitlines()[0]})") from error
    except RuntimeError as error:
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint ({error})") from error
    state, metadata = _unwrap(obj, path)
    shapes = {k: tuple(t.shape) for k, t in state.items()}
    dtypes = {k: str(t.dtype).removeprefix("torch.") for k, t in state.items()}

    def get(opened, key: str) -> np.ndarray:
        tensor = opened[key]
        if not tensor.is_floating_point():
            raise CheckpointError(f"{path}: tensor {key!r} has dtype {tensor.dtype}; expected floating point")
        # A copy: a view would keep the whole memory-mapped file alive inside the converted (aliasing) jax array.
        return tensor.detach().float().numpy().copy()

    return TensorSource(path, "torch", shapes, dtypes, state, get, metadata)


def _unwrap(obj, path: Path) -> tuple[dict, dict]:
    """(state dict, the wrapper's other entries): the latter are already plain data, since weights_only
    unpickling builds nothing else."""
    import torch

    metadata = {}
    for _ in range(2):
        if isinstance(obj, dict) and not any(isinstance(v, torch.Tensor) for v in obj.values()):
            wrapper = next((k for k in WRAPPER_KEYS if isinstance(obj.get(k), dict)), None)
            if wrapper is None:
                break
            metadata.update({k: v for k, v in obj.items() if k != wrapper})
            obj = obj[wrapper]
    if not isinstance(obj, dict) or not obj:
        raise CheckpointError(f"{path}: expected a state dict of tensors (possibly under {WRAPPER_KEYS}), "
                              f"got {type(obj).__name__}")
    not_tensors = sorted(k for k, v in obj.items() if not isinstance(v, torch.Tensor))
    if not_tensors:
        raise CheckpointError(f"{path}: state dict entries that are not tensors: {not_tensors[:10]}")
    return obj, metadata

