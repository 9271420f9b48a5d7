"""One run per workdir: a lock held while a run lives, and a resumed run's settings compared with the stored ones."""

from __future__ import annotations

import json
from pathlib import Path

from unipr3d_jax.folder_lock import FolderInUse, FolderLock
from unipr3d_jax.training.settings import ConfigError

LOCK_FILE = "train.lock"
# Settings a resumed run may change: how it logs, checkpoints and validates, where it stops, how it reads data and
# joins hosts, and where the workdir is (a run moves with its folder: everything in it is found relative to it).
# Everything else (model, data, loss, optimiser, batch, seed, stages, mesh) would make the checkpoint mean something
# other than the workdir says.
SAFE_TO_CHANGE = ("workdir", "max_steps", "max_bad_steps", "log_every_steps", "checkpoint.", "validation.every_steps",
                  "validation.batch_size", "mining.batch_size", "data.workers", "data.stall_timeout", "data.read_ahead",
                  "distributed.", "resume_with_changes", "compile_cache",
                  "data.source", "data.tfds_dir")  # the same images, from the folder or from its TFDS build


class WorkdirLock(FolderLock):
    """One running train.py per workdir (<workdir>/train.lock); a second one is refused as a ConfigError."""

    def __init__(self, workdir: Path):
        super().__init__(workdir, LOCK_FILE, "a running train.py", "wait for it to finish or choose another workdir")

    def acquire(self) -> None:
        try:
            super().acquire()
        except FolderInUse as error:
            raise ConfigError(f"config.workdir: {error}") from None


def _flatten(values, prefix: str = "") -> dict:
    if isinstance(values, dict):
        return {k: v for key, value in values.items() for k, v in _flatten(value, f"{prefix}{key}.").items()}
    return {prefix[:-1]: values}


def changed_settings(stored: dict, new: dict) -> list[str]:
    """The settings (dotted keys) whose values differ and that a resumed run may not change; both configs as JSON
    values."""
    old_flat, new_flat = _flatten(stored), _flatten(new)
    unset = "<unset>"
    differ = sorted(k for k in set(old_flat) | set(new_flat) if old_flat.get(k, unset) != new_flat.get(k, unset))
    return [k for k in differ if not any(k == s or (s.endswith(".") and k.startswith(s)) for s in SAFE_TO_CHANGE)]


def check_resumed_config(stored_path: Path, config) -> None:
    """Refuses a resumed run whose settings differ from those it started with, naming the keys, unless
    `config.resume_with_changes`."""
    if config.get("resume_with_changes", False) or not stored_path.is_file():
        return
    stored = json.loads(stored_path.read_text())
    changed = changed_settings(stored, json.loads(config.to_json_best_effort()))
    if changed:
        raise ConfigError(f"config: resuming {stored_path.parent} with other settings than it started with: "
                          f"{', '.join(changed)} (stored in {stored_path}); set them back, use a new workdir, or "
                          "pass --config.resume_with_changes=True to resume anyway")
