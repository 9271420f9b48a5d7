"""The machines a run can be planned for, as compile-only JAX devices: TPU slices by libtpu's topology names
(`v5e:2x4`, `v5p:2x2x1`) and NVIDIA GPUs by name and count (`h100:8`, `a100-80:1`, `rtx4090:1`). Their facts (memory
per device, peak throughput, the GPU compiler's device description) are the package's `targets.json`, each with its
source. Nothing here needs the accelerator: XLA's own TPU compiler (libtpu, the `plan-tpu` extra) and GPU compiler
(the CUDA plugin, the `plan-gpu` extra) run on this host's CPU."""

from __future__ import annotations

import dataclasses
import importlib.resources
import importlib.util
import json
import os

from unipr3d_jax.plan.roofline import Chip

TPU_EXTRA, GPU_EXTRA = "plan-tpu", "plan-gpu"
# The share of a GPU's memory JAX takes for its arrays unless XLA_PYTHON_CLIENT_MEM_FRACTION says otherwise.
GPU_MEMORY_FRACTION = 0.75


# Without a device XLA cannot autotune, and its default Triton GEMM tilings are refused for some of the model's
# small float32 dots ("Couldn't find output tile sizes"): compile-only GPU programs use cuBLAS GEMMs instead. A real
# run autotunes (and falls back to cuBLAS itself where Triton has no tiling).
GPU_COMPILE_ONLY_OPTIONS = (("xla_gpu_enable_triton_gemm", False),)


class TargetError(ValueError):
    """A target that cannot be named or built here; the message says which and how to fix it."""


@dataclasses.dataclass(frozen=True)
class Target:
    name: str  # as given: "v5e:2x4", "h100:8"
    platform: str  # "tpu" or "gpu"
    chip: str
    devices: tuple  # compile-only jax devices
    memory_bytes: int  # per device
    usable_bytes: int  # what a run's arrays may take of it (GPU: JAX's memory fraction)
    peak_flops: dict  # dtype -> FLOP/s per device
    memory_bandwidth: float  # bytes/s per device
    interconnect_bandwidth: float  # bytes/s from each device to the others, one way
    source: str
    compiler_options: tuple = ()  # (XLA option, value) pairs the planner compiles with

    @property
    def count(self) -> int:
        return len(self.devices)


def facts() -> dict:
    return json.loads(importlib.resources.files("unipr3d_jax.plan").joinpath("targets.json").read_text())


def rates_of_device(device_kind: str):
    """(the targets.json name, its `roofline.Chip`) of a real device by the kind it reports
    (`jax.Device.device_kind`), or None for a kind no entry lists (CPUs among them)."""
    for platform, entries in (("tpu", facts()["tpu"]), ("gpu", facts()["gpu"])):
        for name, entry in entries.items():
            if device_kind in entry["device_kinds"]:
                bandwidth = entry["memory_bandwidth"] if platform == "tpu" else entry["device"]["memory_bandwidth"]
                return name, Chip(entry["peak_flops"], bandwidth, entry["interconnect_bandwidth"], platform)
    return None


def target_names() -> list[str]:
    known = facts()
    return [f"{chip}:<topology>" for chip in known["tpu"]] + [f"{gpu}:<count>" for gpu in known["gpu"]]


def resolve(name: str) -> Target:
    """The compile-only devices and facts of `name`; raises TargetError naming what is wrong or missing."""
    chip, colon, shape = name.partition(":")
    known = facts()
    if not colon or not shape:
        raise TargetError(f"--target {name!r}: expected CHIP:TOPOLOGY or GPU:COUNT, one of {target_names()}")
    if chip in known["tpu"]:
        return _tpu(name, known["tpu"][chip])
    if chip in known["gpu"]:
        if not shape.isdigit() or int(shape) < 1:
            raise TargetError(f"--target {name!r}: the GPU count must be a positive integer, got {shape!r}")
        return _gpu(name, chip, known["gpu"][chip], int(shape))
    raise TargetError(f"--target {name!r}: unknown chip {chip!r}; known: {target_names()}")


def compiler_installed(platform: str) -> bool:
    module = "libtpu" if platform == "tpu" else "jax_plugins.xla_cuda12"
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def _require_compiler(platform: str, name: str) -> None:
    if not compiler_installed(platform):
        extra = TPU_EXTRA if platform == "tpu" else GPU_EXTRA
        raise TargetError(f"--target {name}: XLA's {platform.upper()} compiler is not installed; "
                          f"pip install 'unipr3d-jax[{extra}]'")


def _tpu(name: str, chip: dict) -> Target:
    from jax.experimental import topologies

    _require_compiler("tpu", name)
    # Compile-only: no chip to share, so several planners (or a test and its subprocess) may load libtpu at once.
    os.environ.setdefault("ALLOW_MULTIPLE_LIBTPU_LOAD", "1")
    try:
        devices = tuple(topologies.get_topology_desc(platform="tpu", topology_name=name,
                                                     **_smaller_than_a_host(name)).devices)
    except Exception as error:  # libtpu's message says what it could not build
        raise TargetError(f"--target {name}: libtpu has no such topology: {_first_line(error)}") from None
    return Target(name, "tpu", chip["chip"], devices, chip["memory_bytes"], chip["memory_bytes"],
                  chip["peak_flops"], chip["memory_bandwidth"], chip["interconnect_bandwidth"], chip["source"])


def _smaller_than_a_host(name: str) -> dict:
    """libtpu lays slices out on hosts of 2x2x1 chips; a slice smaller than that (v5e:1x1) is one host of its own
    size."""
    dims = name.partition(":")[2].split("x")
    if not all(d.isdigit() for d in dims):
        return {}
    dims = [int(d) for d in dims] + [1] * (3 - len(dims))
    return {} if dims[0] >= 2 and dims[1] >= 2 else {"chips_per_host_bounds": dims}


def _gpu(name: str, key: str, gpu: dict, count: int) -> Target:
    from jax.experimental import topologies

    _require_compiler("gpu", name)
    fraction = float(os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", GPU_MEMORY_FRACTION))
    memory = gpu["device"]["device_memory_size"]
    try:
        topology = topologies.get_topology_desc(key, "cuda", target_config=gpu_target_config(gpu),
                                                topology=f"1x1x{count}")
    except Exception as error:
        raise TargetError(f"--target {name}: the CUDA plugin could not describe it: {_first_line(error)}") from None
    return Target(name, "gpu", gpu["chip"], tuple(topology.devices), memory, int(memory * fraction),
                  gpu["peak_flops"], gpu["device"]["memory_bandwidth"], gpu["interconnect_bandwidth"], gpu["source"],
                  GPU_COMPILE_ONLY_OPTIONS)


# What every NVIDIA GPU since Volta shares, and the lowest cuDNN the CUDA plugin accepts (the plan-gpu extra's floor).
COMMON_GPU_FACTS = {"threads_per_block_limit": 1024, "threads_per_warp": 32, "block_dim_limit_x": 2147483647,
                    "block_dim_limit_y": 65535, "block_dim_limit_z": 65535, "registers_per_core_limit": 65536,
                    "registers_per_block_limit": 65536}
CUDNN_VERSION = (9, 8)


def gpu_target_config(gpu: dict) -> str:
    """The GpuTargetConfigProto (text form) XLA's GPU compiler takes for a device it cannot query."""
    facts = dict(gpu["device"])
    major, minor = facts.pop("compute_capability")
    lines = [f"  {k}: {v}" for k, v in {**COMMON_GPU_FACTS, **facts}.items()]
    lines.append(f"  cuda_compute_capability {{ major: {major} minor: {minor} }}")
    return ("gpu_device_info {\n" + "\n".join(lines) + "\n}\n" + 'platform_name: "CUDA"\n'
            + f"dnn_version_info {{ major: {CUDNN_VERSION[0]} minor: {CUDNN_VERSION[1]} }}\n"
            + f'device_description_str: "{gpu["chip"]}"\n')


def _first_line(error: BaseException) -> str:
    return (str(error).strip().splitlines() or [type(error).__name__])[0]

