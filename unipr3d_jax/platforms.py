"""JAX on the CPU alone where the machine has no accelerator, so that installed TPU and GPU plugins stay quiet.

The planner's extras (`plan-tpu`, `plan-gpu`) install libtpu and the CUDA plugin beside JAX. JAX initialises every
installed plugin when it first looks for devices: on a machine without the hardware, the CUDA plugin's library
check prints two tracebacks and libtpu a page of TPU_WORKER_HOSTNAMES errors before JAX carries on with the CPU.
Asking for the CPU from the start gives the same devices without that. JAX's own probes (device files, PCI vendor
ids) decide whether there is hardware; a GPU or TPU they see, or a platform the user chose (`JAX_PLATFORMS`, even
empty), leaves JAX's choice as it is. The planner's compile-only devices need no device and still come.
"""

from __future__ import annotations

import os

import jax
from jax._src import hardware_utils, xla_bridge


def visible_accelerators() -> bool:
    """Whether JAX's probes find an NVIDIA or AMD GPU or a TPU on this machine."""
    return (hardware_utils.has_visible_nvidia_gpu() or hardware_utils.num_available_tpu_chips_and_device_id()[0] > 0
            or hardware_utils.num_available_amd_gpus(stop_at=1) > 0)


def cpu_where_no_accelerator() -> None:
    """Sets jax_platforms to "cpu" unless the user chose platforms, JAX has already started, or an accelerator is
    visible."""
    if ("JAX_PLATFORMS" in os.environ or jax.config.jax_platforms or xla_bridge.backends_are_initialized()
            or visible_accelerators()):
        return
    jax.config.update("jax_platforms", "cpu")
