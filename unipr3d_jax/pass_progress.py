"""Describe passes that survive a kill: how far a descriptor store got, recorded beside it.

`<store>.progress.json` holds the settings the pass started with and how many items (whole batches, in order) the
store holds. It is replaced atomically after each batch is flushed to the store, so a pass killed at any point
continues from its first incomplete batch; run again with other settings it is refused, naming them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np

PROGRESS_SUFFIX = ".progress.json"


class ResumeRefused(ValueError):
    """A store described earlier with other settings than this run's."""


class PassProgress:
    """The progress record of the store at `store_path`, for a pass with `settings` (JSON values, compared whole)."""

    def __init__(self, store_path: str | os.PathLike, settings: dict, resume: bool = True):
        self.store = Path(store_path)
        self.path = self.store.with_name(self.store.name + PROGRESS_SUFFIX)
        self.settings, self.resume = settings, resume

    def at(self, store_path: str | os.PathLike) -> "PassProgress":
        """The same pass's record for another store (a process's own part of a split store)."""
        return PassProgress(store_path, self.settings, self.resume)

    def items_done(self, count: int) -> int:
        """How many of the pass's `count` items an earlier run left in the store: 0 without a record (or with
        `resume` off); a record of other settings is refused."""
        settings = dict(self.settings, items=count)
        if not self.resume or not self.path.is_file() or not self.store.is_file():
            return 0
        stored = json.loads(self.path.read_text())
        changed = sorted(k for k in set(stored["settings"]) | set(settings)
                         if stored["settings"].get(k) != settings.get(k))
        if changed:
            raise ResumeRefused(f"config: {self.store} was described earlier with other settings: {', '.join(changed)} "
                                f"(recorded in {self.path}); set them back, choose another workdir, or pass "
                                "--config.resume=False to describe again")
        return int(stored["done"])

    def record(self, count: int, done: int) -> None:
        partial = self.path.with_name(f"{self.path.name}.partial-{os.getpid()}")
        partial.write_text(json.dumps({"settings": dict(self.settings, items=count), "done": done}) + "\n")
        os.replace(partial, self.path)


def agreed_start(progress: PassProgress | None, count: int, each_process: bool = False) -> int:
    """The first item to describe, the same on every process: as process 0 reads it from its record, or, with
    `each_process` (every process keeps its own store and record), the least any process recorded. A refusal on
    any process stops every process."""
    if progress is None:
        return 0
    if jax.process_count() == 1:
        return progress.items_done(count)
    from jax.experimental import multihost_utils

    start, refusal = -1, None
    if each_process or jax.process_index() == 0:
        try:
            start = progress.items_done(count)
        except ResumeRefused as error:
            refusal = error
    if each_process:
        starts = np.asarray(multihost_utils.process_allgather(np.int64(start))).ravel()
        start = -1 if (starts < 0).any() else int(starts.min())
    else:
        start = int(multihost_utils.broadcast_one_to_all(np.int64(start)))
    if refusal is not None:
        raise refusal
    if start < 0:
        raise ResumeRefused(f"config: another process refused to resume its part of {progress.store} (its error "
                            "names the settings)")
    return start
