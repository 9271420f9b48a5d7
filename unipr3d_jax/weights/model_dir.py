"""The project's model directory: one writer and one reader for what the converter and the trainer's export produce.

    <dir>/variables/        Orbax checkpoint of the variables (per-block layout unless config says scan_layers)
    <dir>/config.json       the model config with its kind ("vggt" or "unipr3d") and `format_version`
    <dir>/provenance.json   where the weights came from (the conversion report, or the training run)
    <dir>/files.json        every file of variables/ with its size and sha256 (format 2 on)

A local directory appears atomically (written beside it, then renamed). A bucket has no rename: the directory is
written in place and files.json, written last, commits it; a directory without it is refused. Directories written before `format_version`
existed (with `conversion_report.json` instead of `provenance.json`) are version 0 and read the same way, as are
those of version 1 (without files.json). A missing, cut or changed file of variables/ is refused naming it, before
any array is read.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
from pathlib import Path

import jax
import numpy as np
from flax import traverse_util

from unipr3d_jax.cli import first_line
from unipr3d_jax.config import ModelConfig, model_config_from_dict, model_config_to_dict
from unipr3d_jax.locations import absolute, files_under, is_bucket, location, size_of
from unipr3d_jax.model import variable_shapes
from unipr3d_jax.provenance import content_digest
from unipr3d_jax.staging import remove_staging, staging_path
from unipr3d_jax.weights.finite import check_finite, non_finite_count

FORMAT_VERSION = 2  # 2: files.json
VARIABLES_DIR, CONFIG_FILE, PROVENANCE_FILE, FILES_FILE = "variables", "config.json", "provenance.json", "files.json"


class ModelDirError(ValueError):
    """A directory that is not a readable model directory of this version; the message names the file."""


def config_to_json(config: ModelConfig) -> str:
    return json.dumps({"format_version": FORMAT_VERSION, **model_config_to_dict(config)}, indent=2, sort_keys=True)


def config_from_json(path: Path) -> ModelConfig:
    """The model config stored at `path` (a model directory's config.json, or a training run's model_config.json)."""
    try:
        values = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ModelDirError(f"{path}: not a readable model config ({error})") from error
    if not isinstance(values, dict):
        raise ModelDirError(f"{path}: expected a JSON object, got {type(values).__name__}")
    version = values.pop("format_version", 0)
    if version not in range(FORMAT_VERSION + 1):
        raise ModelDirError(f"{path}: format_version {version!r}; this unipr3d_jax reads versions 0 to "
                            f"{FORMAT_VERSION} (a newer version wrote it: upgrade unipr3d_jax)")
    try:
        return model_config_from_dict(values, str(path))
    except (TypeError, ValueError) as error:  # the config classes' own checks do not know the file
        raise ModelDirError(str(error) if str(path) in str(error) else f"{path}: {error}") from error


def this_process_checkpointer():
    """An Orbax checkpointer that this process uses alone: a model directory is written by one process (also inside
    a multi-process training run, which exports from process 0) and read by each process on its own."""
    import orbax.checkpoint as ocp

    alone = ocp.options.MultiprocessingOptions(primary_host=jax.process_index(),
                                               active_processes={jax.process_index()})
    return ocp.StandardCheckpointer(multiprocessing_options=alone)


def check_output_free(dst: str | os.PathLike) -> Path:
    dst = absolute(location(dst, "output"))
    if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
        raise FileExistsError(f"{dst}: already exists; choose a new output directory or remove it")
    return dst


def write_model_dir(dst: str | os.PathLike, config: ModelConfig, variables, provenance: dict) -> Path:
    """Writes variables, config and provenance into a temporary sibling, then renames it to `dst` (which must not
    exist, or be empty); in a bucket into `dst` itself, files.json last."""
    dst = check_output_free(dst)
    if is_bucket(dst):
        return _write_in_place(dst, config, variables, provenance)
    dst.parent.mkdir(parents=True, exist_ok=True)
    staging = staging_path(dst)
    staging.mkdir()
    quiet_orbax_failures()
    checkpointer = this_process_checkpointer()
    try:
        _write_files(staging, checkpointer, config, variables, provenance)
        if dst.exists():
            dst.rmdir()
        os.replace(staging, dst)
    except (OSError, ValueError) as error:  # Orbax reports a full or read-only disk as ValueError("RESOURCE_...")
        raise OSError(f"{dst}: not written ({first_line(error)}); {_discard(staging, checkpointer)}") from error
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return dst


def _write_files(folder: Path, checkpointer, config: ModelConfig, variables, provenance: dict) -> None:
    checkpointer.save(folder / VARIABLES_DIR, variables)
    checkpointer.wait_until_finished()
    (folder / CONFIG_FILE).write_text(config_to_json(config) + "\n")
    (folder / PROVENANCE_FILE).write_text(json.dumps(provenance, indent=2) + "\n")
    (folder / FILES_FILE).write_text(json.dumps(variables_files(folder / VARIABLES_DIR), indent=1) + "\n")


def _write_in_place(dst, config: ModelConfig, variables, provenance: dict):
    quiet_orbax_failures()
    checkpointer = this_process_checkpointer()
    try:
        _write_files(dst, checkpointer, config, variables, provenance)
    except (OSError, ValueError) as error:
        raise OSError(f"{dst}: not written ({first_line(error)}); what was written there has no {FILES_FILE} and is "
                      "refused as incomplete: remove it before writing again") from error
    return dst


def _discard(staging: Path, checkpointer) -> str:
    """Removes a failed write's staging folder once the checkpointer's writes have ended; what became of it."""
    try:
        # A wait that raised did not wait for Orbax's metadata writes, which may still add files to the folder.
        checkpointer.wait_until_finished()
    except (OSError, ValueError):  # those writes failing too: the first failure is the one reported
        pass
    if remove_staging(staging):
        return "nothing of it was left behind"
    return f"its partial copy {staging} could not be removed"


class _FailuresOrbaxRaises(logging.Filter):
    """Orbax logs a failed write (with tracebacks) from each of its background threads, then raises it where the
    save is awaited: the callers (model directories, training checkpoints) report that once, in one line. Its
    warnings still show."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.levelno >= logging.ERROR and "orbax" in Path(record.pathname).parts)


def quiet_orbax_failures() -> None:
    """Keeps the tracebacks Orbax logs for the failures it raises out of absl's log (once per process)."""
    logger = logging.getLogger("absl")
    if not any(isinstance(f, _FailuresOrbaxRaises) for f in logger.filters):
        logger.addFilter(_FailuresOrbaxRaises())


def variables_files(folder: Path) -> dict:
    """{path under `folder`: {"bytes", "sha256"}} of every file in it."""
    return {str(p.relative_to(folder)): {"bytes": size_of(p), "sha256": content_digest(p)}
            for p in files_under(folder)}


def _recorded_files(directory: Path) -> dict | None:
    """files.json's record (None for a directory of a version before it)."""
    path = directory / FILES_FILE
    if not path.is_file():
        if is_bucket(directory):
            raise ModelDirError(f"{path}: missing, so the model directory in the bucket was not completely written "
                                "(files.json is its last file); write it again")
        if json.loads((directory / CONFIG_FILE).read_text()).get("format_version", 0) >= 2:
            raise ModelDirError(f"{path}: missing (a model directory of format 2 lists its files there); convert or "
                                "export the model again")
        return None
    try:
        listed = json.loads(path.read_text())
        return {name: (int(entry["bytes"]), str(entry["sha256"])) for name, entry in listed.items()}
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as error:
        raise ModelDirError(f"{path}: not a readable list of the variables' files ({error!r})") from error


def _check_files(directory: Path, recorded: dict) -> None:
    """Every recorded file present with its recorded size and sha256 (zstd-compressed chunks carry no checksum: a
    changed byte can decompress to other weights without a word)."""
    for name, (size, digest) in recorded.items():
        path = directory / VARIABLES_DIR / name
        if not path.is_file():
            raise ModelDirError(f"{path}: missing (listed in {directory / FILES_FILE}); the model directory is "
                                "incomplete: copy it again, or convert or export the model again")
        if size_of(path) != size:
            raise ModelDirError(f"{path}: {size_of(path)} bytes where {directory / FILES_FILE} records {size}; "
                                "the model directory is damaged: copy it again, or convert or export the model again")
        if content_digest(path) != digest:
            raise ModelDirError(f"{path}: its sha256 differs from the one {directory / FILES_FILE} records; the model "
                                "directory is damaged: copy it again, or convert or export the model again")


def storage_reason(error: BaseException) -> str:
    """The first line of the innermost cause that is not TensorStore's dump of its own spec."""
    chain = [error]
    while chain[-1].__cause__ is not None or chain[-1].__context__ is not None:
        chain.append(chain[-1].__cause__ or chain[-1].__context__)
    plain = [e for e in chain if "TensorStore details" not in str(e)]
    return first_line(plain[-1] if plain else error)


@contextlib.contextmanager
def quiet_storage_reads():
    """Keeps asyncio's report of each failed read task (Orbax reads arrays in asyncio tasks; one damaged file fails
    hundreds, each logged with its TensorStore spec) out of the log: the failure is raised, and reported once."""
    logger = logging.getLogger("asyncio")
    disabled, logger.disabled = logger.disabled, True
    try:
        yield
    finally:
        logger.disabled = disabled


def is_model_dir(path: Path) -> bool:
    return path.is_dir() and (path / CONFIG_FILE).is_file() and (path / VARIABLES_DIR).is_dir()


def read_model_dir(directory: Path, runtime_changes: dict, allow_non_finite: bool = False) -> tuple[ModelConfig, dict]:
    """(config with `runtime_changes` applied, variables on this process's first device); the stored shapes must
    be those the config needs, and the values finite unless `allow_non_finite`."""
    if not is_model_dir(directory):
        raise ModelDirError(f"{directory}: not a model directory (expected {CONFIG_FILE} and {VARIABLES_DIR}/)")
    config = config_from_json(directory / CONFIG_FILE).replace(**runtime_changes)
    recorded = _recorded_files(directory)  # None: a directory of a version before files.json
    if recorded is not None:
        _check_files(directory, recorded)
    expected = variable_shapes(config)
    checkpointer = this_process_checkpointer()
    try:
        with quiet_storage_reads():
            stored = traverse_util.flatten_dict(
                checkpointer.metadata(absolute(directory) / VARIABLES_DIR).item_metadata.tree)
    except Exception as error:  # noqa: BLE001 - Orbax and TensorStore raise many types for missing files
        raise ModelDirError(f"{directory / VARIABLES_DIR}: an incomplete or damaged Orbax checkpoint "
                            f"({storage_reason(error)})") from error
    stored_shapes = {path: tuple(meta.shape) for path, meta in stored.items()}
    if stored_shapes != expected:
        missing = sorted("/".join(p) for p in set(expected) - set(stored_shapes))
        extra = sorted("/".join(p) for p in set(stored_shapes) - set(expected))
        wrong = sorted(f"{'/'.join(p)}: stored {stored_shapes[p]}, config needs {s}"
                       for p, s in expected.items() if p in stored_shapes and stored_shapes[p] != s)
        raise ModelDirError(f"{directory}: stored variables do not match {CONFIG_FILE}: missing {missing}, "
                            f"unexpected {extra}, shape mismatches {wrong}")
    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])  # not the devices of the process that wrote it
    target = traverse_util.unflatten_dict({p: jax.ShapeDtypeStruct(s, np.float32, sharding=here)
                                           for p, s in expected.items()})
    try:
        with quiet_storage_reads():
            variables = checkpointer.restore(absolute(directory) / VARIABLES_DIR, target)
    except Exception as error:  # noqa: BLE001 - as above
        raise ModelDirError(f"{directory / VARIABLES_DIR}: the stored arrays cannot be read, the checkpoint is "
                            f"incomplete or damaged ({storage_reason(error)})") from error
    check_finite({"/".join(p): non_finite_count(v) for p, v in traverse_util.flatten_dict(variables).items()},
                 str(directory), allow_non_finite)
    return config, variables
