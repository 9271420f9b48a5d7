"""Describe passes that survive a kill: how far a descriptor store got, recorded beside it, and proved on resume.

`<store>.progress.json` holds what the pass's descriptors depend on (its settings and the identity of its inputs,
compared whole), settings derived from the machine (recorded, not compared), how many items (whole batches, in
order) the store holds, and the sha256 of the store's rows up to there. It is replaced atomically after each batch
is flushed to the store (in a bucket: uploaded whole, after the store's new chunk), so a pass killed at any point
continues from its first incomplete batch. A resume is refused, naming the file and what differs, where the settings
or inputs changed, where the record cannot be read, or where the store does not hold exactly the rows the record
counts (cut short, extended, changed, or a record ahead of its store): no row that was never written is ever scored.
"""

from __future__ import annotations

import hashlib
import json
import os

import jax
import numpy as np

from unipr3d_jax.locations import atomic_write, location
from unipr3d_jax.retrieval.store import prefix_digest, store_exists

PROGRESS_SUFFIX = ".progress.json"
REMEDY = "choose another workdir, or pass --config.resume=False to describe again"


class ResumeRefused(ValueError):
    """A store whose record does not prove that it holds this pass's first items."""


class PassProgress:
    """The progress record of the store at `store_path`, for a pass with `settings` (JSON values, compared whole)
    and `derived` settings (recorded only: a batch size rounded up for the process count, say)."""

    def __init__(self, store_path: str | os.PathLike, settings: dict, resume: bool = True,
                 derived: dict | None = None):
        self.store = location(store_path, "store")
        self.path = self.store.with_name(self.store.name + PROGRESS_SUFFIX)
        self.settings, self.resume, self.derived = settings, resume, dict(derived or {})
        self._proven = (0, 0, hashlib.sha256())  # (items, rows, sha256 of those rows) proved by items_done
        self._proved_for: int | None = None  # the item count items_done proved the store for
        self._parts: dict[str, PassProgress] = {}

    def at(self, store_path: str | os.PathLike) -> "PassProgress":
        """The same pass's record for another store (a process's own part of a split store): one object per
        store, so what it proved is proved once."""
        path = location(store_path, "store")
        if os.fspath(path) == os.fspath(self.store):
            return self
        return self._parts.setdefault(os.fspath(path), PassProgress(path, self.settings, self.resume, self.derived))

    def recorded_settings(self) -> dict | None:
        """The settings the record was written with (None without one); ResumeRefused for a damaged record."""
        return self._read()["settings"] if self.path.is_file() else None

    def items_done(self, count: int) -> int:
        """How many of the pass's `count` items an earlier run provably left in the store: 0 without a record or
        store (or with `resume` off). Raises ResumeRefused for other settings, a damaged record, or a store that
        does not hold the rows the record counts."""
        if not self.resume or not self.path.is_file() or not store_exists(self.store):
            return 0
        if self._proved_for == count:
            return self._proven[0]
        record = self._read()
        settings = dict(self.settings, items=count)
        changed = sorted(k for k in set(record["settings"]) | set(settings)
                         if record["settings"].get(k) != settings.get(k))
        if changed:
            raise ResumeRefused(f"config: {self.store} was described earlier with other inputs or settings: "
                                f"{', '.join(changed)} (recorded in {self.path}); set them back, {REMEDY}")
        digest = self._prefix_digest(record["rows"])
        if digest.hexdigest() != record["rows_sha256"]:
            raise ResumeRefused(f"{self.store}: its first {record['rows']} rows are not those {self.path} "
                                f"recorded (the store was changed, or the record is ahead of it); {REMEDY}")
        self._proven, self._proved_for = (record["done"], record["rows"], digest), count
        return record["done"]

    def digest_at(self, done: int, rows: int):
        """The running sha256 of the store's first `rows` rows, which hold its first `done` items: at most the
        items proved (`items_done`), whose every prefix is proved with them."""
        if done == 0:
            return hashlib.sha256()
        proven_done, proven_rows, digest = self._proven
        if done > proven_done or rows > proven_rows:
            raise ResumeRefused(f"{self.path}: proves {proven_done} items, not the {done} this pass resumes from; "
                                f"{REMEDY}")
        return digest.copy() if rows == proven_rows else self._prefix_digest(rows)

    def record(self, count: int, done: int, rows: int, digest) -> None:
        """Records that the store holds the pass's first `done` items as its first `rows` rows, whose sha256
        object is `digest`."""
        record = {"settings": dict(self.settings, items=count), "derived": self.derived, "done": done, "rows": rows,
                  "rows_sha256": digest.hexdigest()}
        atomic_write(self.path, lambda f: f.write(json.dumps(record).encode() + b"\n"))

    def _prefix_digest(self, rows: int):
        try:
            return prefix_digest(self.store, rows)
        except ValueError as error:
            raise ResumeRefused(f"{error}; {self.path} cannot be resumed from: {REMEDY}") from None

    def _read(self) -> dict:
        try:
            record = json.loads(self.path.read_text())
            if not isinstance(record["settings"], dict) or not all(
                    isinstance(record[k], int) and record[k] >= 0 for k in ("done", "rows")) or not isinstance(
                    record["rows_sha256"], str):
                raise ValueError("a field holds the wrong type")
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise ResumeRefused(f"{self.path}: not a readable progress record ({type(error).__name__}: {error}); "
                                f"{REMEDY}") from None
        return record


def agreed_start(progress: PassProgress | None, count: int, each_process: bool = False) -> int:
    """The first item to describe, the same on every process: as process 0 proves it from its record, or, with
    `each_process` (every process keeps its own store and record), the least any process proved. A refusal on any
    process stops every process."""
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
                            f"names the file); {REMEDY}")
    return start
