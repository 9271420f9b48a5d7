"""JAX on the CPU alone where the machine has no accelerator, so that installed TPU and GPU plugins stay quiet.

The planner's extras (`plan-tpu`, `plan-gpu`) install libtpu and the CUDA plugin beside JAX. JAX initialises every
installed plugin when it first looks for devices: on a machine without the hardware, the CUDA plugin's library
check prints two tracebacks and libtpu a page of TPU_WORKER_HOSTNAMES errors before JAX carries on with the CPU.
Asking for the CPU from the start gives the same devices without that. JAX's own probes (Linux device files, PCI
vendor ids) decide whether there is hardware. JAX's choice is left as it is where they see a GPU or TPU, where the
user chose platforms (`JAX_PLATFORMS`, even empty), off Linux, and where a plugin is installed whose hardware they
cannot see (Metal, oneAPI, any other than CUDA's and ROCm's). The planner's compile-only devices need no device and
still come.
"""

from __future__ import annotations

import importlib.metadata
import os
import pkgutil
import re
import sys

import jax
from jax._src import hardware_utils, xla_bridge

_PROBED_PLUGINS = re.compile(r"xla_(cuda|rocm)\d*$")  # the plugins whose hardware the probes below look for


def visible_accelerators() -> bool:
    """Whether JAX's probes find an NVIDIA or AMD GPU or a TPU on this machine."""
    return (hardware_utils.has_visible_nvidia_gpu() or hardware_utils.num_available_tpu_chips_and_device_id()[0] > 0
            or hardware_utils.num_available_amd_gpus(stop_at=1) > 0)


def installed_plugins() -> set[str]:
    """The names of the PJRT plugins JAX would load: jax_plugins' modules and the entry points of that group."""
    names = {entry.name for entry in importlib.metadata.entry_points(group="jax_plugins")}
    try:
        import jax_plugins
    except ImportError:
        return names
    return names | {module.name for module in pkgutil.iter_modules(jax_plugins.__path__)}


def cpu_where_no_accelerator() -> None:
    """Sets jax_platforms to "cpu" unless the user chose platforms, JAX has already started, the machine is not
    Linux, a plugin is installed that the probes know nothing of, or an accelerator is visible."""
    if ("JAX_PLATFORMS" in os.environ or jax.config.jax_platforms or xla_bridge.backends_are_initialized()
            or not sys.platform.startswith("linux")
            or any(not _PROBED_PLUGINS.match(name) for name in installed_plugins()) or visible_accelerators()):
        return
    jax.config.update("jax_platforms", "cpu")
