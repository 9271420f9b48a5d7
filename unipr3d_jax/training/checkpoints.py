"""Training checkpoints: what a run changes of its train state, the data position and the fingerprint of the
weights it keeps frozen, in one Orbax checkpoint per step.

A checkpoint holds the variables some stage of the run trains, the optimiser state, the RNG and the counters; the
frozen rest (converted VGGT weights, 3.45 GiB of the 3.63 GiB of a seq5 state) is what the run started from and is
read from there again on resume, after its fingerprint is checked against the checkpoint's.

Orbax writes each checkpoint into a temporary directory and renames it when complete, so a run killed during a
save still has its previous checkpoint; `latest_step` only sees complete ones. SIGTERM (preemption) asks the loop
to save at the next step boundary and stop.
"""

from __future__ import annotations

import hashlib
import signal
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import traverse_util

from unipr3d_jax.cli import first_line
from unipr3d_jax.locations import absolute, location
from unipr3d_jax.staging import remove_staging
from unipr3d_jax.training.step import TrainState
from unipr3d_jax.weights.model_dir import quiet_orbax_failures, quiet_storage_reads, storage_reason


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (full or read-only disk); the earlier ones are untouched."""


class CheckpointReadError(ValueError):
    """A checkpoint that does not read back whole (missing or truncated files)."""


class FrozenWeightsChanged(ValueError):
    """The frozen weights a run starts from are not those its checkpoint was trained on."""


def fingerprint(variables: dict) -> str:
    """sha256 of a variable tree: every leaf's path, dtype, shape and bytes, in path order."""
    digest = hashlib.sha256()
    for path, leaf in sorted(traverse_util.flatten_dict(variables).items()):
        value = np.ascontiguousarray(jax.device_get(leaf))
        digest.update(f"{'/'.join(path)}:{value.dtype.str}:{value.shape};".encode())
        digest.update(memoryview(value).cast("B"))
    return digest.hexdigest()


class TrainCheckpoints:
    """Saves every `every_steps` steps (and when forced), keeps the last `keep`, restores the latest."""

    def __init__(self, directory: Path, every_steps: int, keep: int):
        if every_steps < 1 or keep < 1:
            raise ValueError(f"checkpoint.every_steps and checkpoint.keep must be >= 1, got {every_steps}, {keep}")
        # Asynchronous saves copy device arrays to host memory before training goes on; on CPU that "copy" can be
        # a view of a buffer the next (donating) step reuses, so CPU runs save synchronously.
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                               enable_async_checkpointing=jax.default_backend() != "cpu")
        self._manager = ocp.CheckpointManager(absolute(location(directory, "checkpoints")), options=options)
        quiet_orbax_failures()  # a failed save is raised here as CheckpointWriteError, one line
        self._every = every_steps
        self._last_saved = self._manager.latest_step()

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        """The steps of the complete checkpoints, oldest first."""
        return sorted(self._manager.all_steps())

    def set_aside(self, step: int) -> Path:
        """Renames an unreadable checkpoint to <step>.damaged (kept for inspection, no longer a step), so that the
        run can save that step again."""
        source = self._manager.directory / str(step)
        target = source.with_name(f"{step}.damaged")
        if jax.process_index() == 0:
            source.rename(target)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils
            multihost_utils.sync_global_devices(f"checkpoint {step} set aside")
        self._manager.reload()
        self._last_saved = self._manager.latest_step()
        return target

    def due(self, step: int) -> bool:
        """Whether `save` at this step writes without being forced."""
        return step % self._every == 0 and step != self._last_saved

    def save(self, step: int, state: TrainState, data_state: dict, frozen_fingerprint: str,
             force: bool = False) -> bool:
        """Starts a save (asynchronously) of `state` (the part of the train state that changes) at every
        `every_steps`-th step, or when `force`d, unless this step is saved already; returns whether it did."""
        if step == self._last_saved or not (force or self.due(step)):
            return False
        try:
            self._manager.save(step, args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data_state),
                frozen=ocp.args.JsonSave({"fingerprint": frozen_fingerprint})), force=True)
        except Exception as error:  # noqa: BLE001 - a full or read-only disk surfaces as many error types
            raise self._write_error(step, error) from error
        self._last_saved = step
        return True

    def _write_error(self, step: int, error: BaseException) -> "CheckpointWriteError":
        return CheckpointWriteError(f"{self._manager.directory}: cannot write the checkpoint of step {step} "
                                    f"({first_line(error)}); {self._discard_partial(step)}the earlier checkpoints "
                                    f"{self.all_steps()} are intact")

    def _discard_partial(self, step: int) -> str:
        """Removes the temporary folder Orbax left of a failed save (process 0, which writes the folders); what
        became of it, for the error."""
        if jax.process_index() != 0:
            return ""
        left = [p for p in self._manager.directory.glob(f"{step}.orbax-checkpoint-tmp*")
                if not remove_staging(p)]
        return f"its partial copy {left[0]} could not be removed; " if left else "nothing of it was left behind; "

    def restore(self, step: int, like: TrainState) -> tuple[TrainState, dict, str]:
        """The saved state at `step` with the structure, dtypes and shardings of `like`, the data position, and the
        fingerprint of the frozen weights it was trained on."""
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        try:
            with quiet_storage_reads():
                restored = self._manager.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore(),
                    frozen=ocp.args.JsonRestore()))
        except Exception as error:  # noqa: BLE001 - Orbax and TensorStore raise many types for damaged files
            raise CheckpointReadError(f"checkpoint {step} cannot be read ({storage_reason(error)}) in "
                                      f"{self._manager.directory}") from error
        return restored.state, restored.data, restored.frozen["fingerprint"]

    def wait(self) -> None:
        try:
            self._manager.wait_until_finished()
        except Exception as error:  # noqa: BLE001 - an asynchronous save that failed
            raise self._write_error(self._last_saved, error) from error

    def close(self) -> None:
        self._manager.close()


class StopRequest:
    """Set by SIGTERM (or SIGINT); the loop asks between steps, saves and stops. One process answers at every step;
    several must stop at the same step, which takes a collective: they agree every `every` steps only."""

    def __init__(self, every: int = 1):
        self.signal: int | None = None
        self._every = every
        self._previous = {s: signal.signal(s, self._handle) for s in (signal.SIGTERM, signal.SIGINT)}

    def _handle(self, signum, frame):
        self.signal = signum

    def requested(self, step: int) -> bool:
        if jax.process_count() == 1:
            return self.signal is not None
        if step % self._every:
            return False
        from jax.experimental import multihost_utils
        return bool(multihost_utils.process_allgather(self.signal is not None).any())

    def restore_handlers(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
