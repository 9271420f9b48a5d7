"""Where database rows go on devices, and whether a resident database fits them."""

from __future__ import annotations

import os
import resource
from pathlib import Path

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
    available memory shared by the host's CPU devices (CPU devices report no allocator statistics), less where the
    process's address-space limit (`ulimit -v`) leaves less room."""
    stats = device.memory_stats()
    if stats and "bytes_limit" in stats:
        return stats["bytes_limit"] - stats.get("bytes_in_use", 0)
    available = min(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), address_space_room())
    return available // len([d for d in jax.local_devices() if d.platform == device.platform])


def address_space_room() -> int:
    """Bytes this process may still map under its address-space limit (unlimited: a number no machine has)."""
    limit = resource.getrlimit(resource.RLIMIT_AS)[0]
    if limit == resource.RLIM_INFINITY:
        return 2 ** 62
    mapped_pages = int(Path("/proc/self/statm").read_text().split()[0])
    return max(limit - mapped_pages * os.sysconf("SC_PAGE_SIZE"), 0)


def check_resident_fit(shard_bytes: int, devices, shape) -> None:
    """Refuses a resident database whose shard would take more than half of a device's free memory (the rest is
    for the distances of a query block and the merge), or on CPU devices a third (the host's memory holds the rows
    staged for each device too)."""
    free = min(free_device_bytes(d) for d in devices)
    share = 3 if any(d.platform == "cpu" for d in devices) else 2
    if share * shard_bytes > free:
        raise resident_too_big(shard_bytes, devices, shape, f"over 1/{share} of the {free / 2**30:.2f} GiB free on "
                                                            "the fullest")


def resident_too_big(shard_bytes: int, devices, shape, why: str) -> ValueError:
    return ValueError(f"search_mode 'resident': the database ({shape[0]:,} x {shape[1]}) needs "
                      f"{shard_bytes / 2**30:.2f} GiB on each of {len(devices)} devices, {why}; use search_mode "
                      "'stream' (any size)")
