"""Where database rows go on devices, and whether a resident database fits them."""

from __future__ import annotations

import os

import jax
import numpy as np


def device_rows_dtype(dtype, devices) -> np.dtype:
    """The dtype database rows are placed on `devices` in: as stored, except float16 on CPU devices, widened on the
    host. XLA's CPU code converts float16 with F16C instructions, which older x86 CPUs lack (the program then fails
    to link), and a CPU device's memory is the host's anyway."""
    if np.dtype(dtype) == np.float16 and any(d.platform == "cpu" for d in devices):
        return np.dtype(np.float32)
    return np.dtype(dtype)


def free_device_bytes(device) -> int:
    """What `device` can still allocate: its allocator's limit less what is in use (accelerators), or the host's
    available memory shared by the host's CPU devices (CPU devices report no allocator statistics)."""
    stats = device.memory_stats()
    if stats and "bytes_limit" in stats:
        return stats["bytes_limit"] - stats.get("bytes_in_use", 0)
    available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return available // len([d for d in jax.local_devices() if d.platform == device.platform])


def check_resident_fit(shard_bytes: int, devices, shape) -> None:
    """Refuses a resident database whose shard would take more than half of a device's free memory (the rest is
    for the distances of a query block and the merge)."""
    free = min(free_device_bytes(d) for d in devices)
    if 2 * shard_bytes > free:
        raise ValueError(f"search_mode 'resident': the database ({shape[0]:,} x {shape[1]}) needs "
                         f"{shard_bytes / 2**30:.2f} GiB on each of {len(devices)} devices, over half of the "
                         f"{free / 2**30:.2f} GiB free on the fullest; use search_mode 'stream' (any size)")
