"""Devices and hosts: the (data, model) mesh every computation runs on, how parameters and batches are laid out on
it, and joining several processes into one JAX job.

Batches are split over the "data" axis; weights with two or more dimensions are split over the "model" axis (when it
has more than one device) and replicated otherwise. With several processes each one provides only the rows of a
global batch that its own devices hold.
"""

from __future__ import annotations

import functools
import threading

import jax
import numpy as np
from jax.sharding import AxisType, NamedSharding, PartitionSpec

from unipr3d_jax.cli import exit_at_once

DATA, MODEL = "data", "model"
# A config's `distributed` section (train.py and eval.py): see `initialize_distributed`.
# initialization_timeout: seconds for every process to join; then one error line and exit status 2.
DISTRIBUTED_DEFAULTS = dict(enabled=False, coordinator_address="", num_processes=0, process_id=-1,
                            initialization_timeout=120)


def make_mesh(model_axis: int = 1, devices=None) -> jax.sharding.Mesh:
    """A (data, model) mesh over all devices; `model_axis` devices share each copy of the parameters."""
    devices = jax.devices() if devices is None else devices
    if model_axis < 1 or len(devices) % model_axis:
        raise ValueError(f"mesh.model={model_axis} must divide the {len(devices)} devices")
    return jax.make_mesh((len(devices) // model_axis, model_axis), (DATA, MODEL),
                         axis_types=(AxisType.Auto, AxisType.Auto), devices=devices)


def leaf_sharding(mesh, shape) -> NamedSharding:
    """Weights with 2+ dimensions are split over "model" along their largest divisible dimension; the rest (and
    everything when the model axis has one device) is replicated. A rule of shape alone, so parameters and
    their optimiser moments always agree."""
    size = mesh.shape[MODEL]
    spec = [None] * len(shape)
    if size > 1 and len(shape) >= 2:
        for dim in sorted(range(len(shape)), key=lambda d: -shape[d]):
            if shape[dim] % size == 0:
                spec[dim] = MODEL
                break
    return NamedSharding(mesh, PartitionSpec(*spec))


def tree_sharding(mesh, tree):
    """`leaf_sharding` for every leaf of a pytree (variables, a train state)."""
    return jax.tree.map(lambda x: leaf_sharding(mesh, np.shape(x)), tree)


def abstract_on_mesh(mesh, tree):
    """ShapeDtypeStructs of the pytree's leaves carrying the shardings `tree_sharding` gives them."""
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), tree,
                        tree_sharding(mesh, tree))


def put_on_mesh(mesh, tree):
    """The pytree on the mesh, laid out by `tree_sharding` (a no-op for leaves already laid out so). With several
    processes, a leaf that each process holds whole (loaded or computed alike in every process) becomes a global
    array from this process's copy, since JAX does not move data between hosts."""

    def put(leaf, sharding):
        if jax.process_count() == 1 or (isinstance(leaf, jax.Array) and not leaf.is_fully_addressable):
            return jax.device_put(leaf, sharding)
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(put, tree, tree_sharding(mesh, tree))


def traced_on(mesh, fn):
    """`fn` traced with `mesh` as the context mesh: what runs inside knows the platform and the axes it is built for
    (`attention.program_platform`, the fused kernels' `shard_map`). Every jitted program of the model goes through
    this, so a program compiled for another platform's devices makes that platform's choices."""

    @functools.wraps(fn)
    def on_mesh(*args, **kwargs):
        with jax.sharding.use_abstract_mesh(mesh.abstract_mesh):
            return fn(*args, **kwargs)

    return on_mesh


def batch_sharding(mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA))


def replicated(mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def data_axis_size(mesh) -> int:
    return mesh.shape[DATA]


def process_rows(mesh, global_rows: int) -> slice:
    """The rows of a (global_rows, ...) batch split over the data axis that this process's devices hold (all of
    them with one process); `global_rows` must be divisible by the data axis."""
    indices = batch_sharding(mesh).addressable_devices_indices_map((global_rows,))
    starts = [index[0].start or 0 for index in indices.values()]
    stops = [global_rows if index[0].stop is None else index[0].stop for index in indices.values()]
    return slice(min(starts), max(stops))


def global_batch(mesh, local: dict) -> dict:
    """This process's rows of a batch to global arrays split over the data axis (one process: the whole batch)."""
    sharding = batch_sharding(mesh)
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local.items()}


def initialize_distributed(settings) -> None:
    """`jax.distributed.initialize()` for a config's `distributed` section (training and evaluation share it):
    nothing unless enabled; the cluster found automatically (TPU, Slurm, Open MPI), or the explicit coordinator
    address, process count and id when an address is given."""
    if not settings.enabled:
        return
    explicit = {}
    if settings.coordinator_address:
        check_coordinator_address(settings.coordinator_address)  # JAX crashes on some malformed ones
        explicit = dict(coordinator_address=settings.coordinator_address, num_processes=settings.num_processes,
                        process_id=settings.process_id)
    timeout = settings.get("initialization_timeout", DISTRIBUTED_DEFAULTS["initialization_timeout"])
    if isinstance(timeout, bool) or not isinstance(timeout, int) or timeout < 1:
        raise ValueError(f"config.distributed.initialization_timeout: expected whole seconds >= 1, got {timeout!r}")
    # JAX aborts the process when its own timeout expires (no exception to catch): ours comes first.
    watchdog = threading.Timer(timeout, _not_joined, args=(settings, timeout))
    watchdog.daemon = True
    watchdog.start()
    try:
        jax.distributed.initialize(**explicit, initialization_timeout=timeout + 60)
    finally:
        watchdog.cancel()


def check_coordinator_address(address: str, name: str = "config.distributed.coordinator_address") -> None:
    """Raises naming the setting `name` unless `address` is host:port."""
    host, colon, port = address.rpartition(":")
    if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{name}: expected host:port with a port in 1-65535, got {address!r}")


def _not_joined(settings, timeout: int) -> None:
    where = settings.coordinator_address or "the coordinator found automatically"
    exit_at_once(f"config.distributed: process {settings.process_id} of {settings.num_processes} did not join "
                 f"{where} within {timeout} s (config.distributed.initialization_timeout); check that every process "
                 "runs with the same coordinator_address and num_processes, that process 0 is up, and that its port "
                 "is reachable from here")
