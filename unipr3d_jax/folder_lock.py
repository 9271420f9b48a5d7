"""One writer per folder: an exclusive `flock` on a file in it, held while the writing process lives."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path


class FolderInUse(ValueError):
    """The folder's lock is held by another living process; the message names the folder, the holder and its pid."""


class FolderLock:
    """An exclusive `flock` on <folder>/<name>, released when the process exits however it exits (so a lock left by a
    killed process is no lock). The file records the holder's pid for the message a second writer gets; `holder`
    says what holds it ("a running train.py") and `advice` what to do instead."""

    def __init__(self, folder: Path, name: str, holder: str, advice: str):
        self.path = Path(folder) / name
        self.holder, self.advice = holder, advice
        self._file = None

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(self.path, "a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            pid = handle.read().strip() or "unknown"
            handle.close()
            raise FolderInUse(f"{self.path.parent} is in use by {self.holder} (pid {pid}); {self.advice}") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        self._file = handle

    def release(self) -> None:
        if self._file is not None:
            fcntl.flock(self._file, fcntl.LOCK_UN)
            self._file.close()
            self._file = None

    def __enter__(self) -> FolderLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
