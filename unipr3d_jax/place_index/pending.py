"""A place index build as a transaction. Its descriptors go to `pending.npy` (with several processes, a part
each) with a progress record (`pass_progress`) naming what they were computed from: the index's identity, the
ordered items, every image's size and modification time, and the generation of the index they append to. The
build commits when index.json is replaced naming the build; only then are the pending files removed. A build
stopped before the commit continues from its record when run again on the same inputs (other inputs: from the
start, saying why); one stopped after it is recognised by its name in index.json, so running it again adds
nothing twice.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import sys
from pathlib import Path

import numpy as np

from unipr3d_jax.pass_progress import PROGRESS_SUFFIX, PassProgress, ResumeRefused
from unipr3d_jax.place_index.storage import part_path
from unipr3d_jax.provenance import files_digest, items_digest
from unipr3d_jax.retrieval.store import remove_store

PENDING_FILE = "pending.npy"
_PENDING_NAME = re.compile(r"pending(\.process-\d+-of-\d+)?\.npy(" + re.escape(PROGRESS_SUFFIX) + ")?")


@dataclasses.dataclass(frozen=True)
class PendingBuild:
    """This build's pending store (`progress`; `own`: this process's part of it) and its name, the sha256 of what
    its descriptors depend on, which index.json records when the build commits."""

    progress: PassProgress
    own: PassProgress
    name: str

    def remove(self) -> None:
        """Removes this process's pending part (after the commit: a kill before keeps them)."""
        self.own.path.unlink(missing_ok=True)
        remove_store(self.own.store)


def pending_build(index: Path, settings: dict, items: list[list[str]], process: int, processes: int) -> PendingBuild:
    """The pending store of a build of `items` with `settings` (JSON values, with the generation appended to)."""
    settings = dict(settings, item_list_sha256=items_digest(items), image_files_sha256=files_digest(items))
    progress = PassProgress(index / PENDING_FILE, settings)
    return PendingBuild(progress, progress.at(part_path(index / PENDING_FILE, process, processes)),
                        _build_name(dict(settings, items=len(items))))


def _build_name(recorded_settings: dict) -> str:
    return hashlib.sha256(json.dumps(recorded_settings, sort_keys=True).encode()).hexdigest()


def committed_earlier(build: PendingBuild, meta: dict | None, items: int, split: bool) -> str | None:
    """Whether index.json already names the build whose pending part is here (one stopped after its commit): None
    (not committed), "same" (it was this build, but for the generation it appended to) or "other"; as any process
    finds it (a process may have removed its part before the stop)."""
    found = 0
    if meta is not None and build.own.path.is_file():
        try:
            recorded = build.own.recorded_settings()
        except ResumeRefused:  # a damaged record: not proved committed, so the build resumes (or restarts) below
            recorded = None
        if recorded is not None and _build_name(recorded) == meta.get("build"):
            ours = dict(build.progress.settings, items=items)
            found = 2 if _but_generation(recorded) == _but_generation(ours) else 1
    if split:
        from jax.experimental import multihost_utils

        found = int(np.asarray(multihost_utils.process_allgather(np.int32(found))).max())
    return {0: None, 1: "other", 2: "same"}[found]


def _but_generation(settings: dict) -> dict:
    return {k: v for k, v in settings.items() if k != "appends_to"}


def resumable(build: PendingBuild, items: int) -> PendingBuild:
    """The build, set to start over where its pending part was left by a build of other inputs or settings, or
    cannot be proved (saying why)."""
    try:
        build.own.items_done(items)
        return build
    except ResumeRefused as why:
        print(f"{build.own.store}: the unfinished build left there cannot be continued ({why}); describing from "
              "the start", file=sys.stderr)
    fresh = PassProgress(build.progress.store, build.progress.settings, resume=False)
    return dataclasses.replace(build, progress=fresh, own=fresh.at(build.own.store))


def remove_other_counts(index: Path, processes: int) -> None:
    """Removes the pending files of an unfinished build on another number of processes, saying so."""
    ours = {part_path(index / PENDING_FILE, p, processes).name for p in range(processes)}
    ours |= {name + PROGRESS_SUFFIX for name in ours}
    stale = sorted(p for p in index.glob("pending*") if _PENDING_NAME.fullmatch(p.name) and p.name not in ours)
    if stale:
        print(f"{index}: removed {len(stale)} file(s) of an unfinished build on another number of processes "
              f"({', '.join(p.name for p in stale)}); this build on {processes} describes its items itself",
              file=sys.stderr)
        for path in stale:
            path.unlink(missing_ok=True)
