"""One writer per folder: an exclusive `flock` on a file in it, held while the writing process lives; in a bucket,
which has no `flock`, an object created only where none exists, removed on release."""

from __future__ import annotations

import datetime
import fcntl
import json
import os
import socket

from unipr3d_jax.locations import create_exclusively, is_bucket, location
from unipr3d_jax.staging import running


class FolderInUse(ValueError):
    """The folder's lock is held by another living process; the message names the folder, the holder and its pid."""


class FolderLock:
    """An exclusive `flock` on <folder>/<name>, released when the process exits however it exits (so a lock left by a
    killed process is no lock). The file records the holder's pid for the message a second writer gets; `holder`
    says what holds it ("a running train.py") and `advice` what to do instead.

    In a bucket the lock is the object <folder>/<name>, naming its holder's host, pid and start. A killed process
    cannot remove it: a lock of a process of this host that is no longer running is taken over; any other is
    refused naming its holder and the object to delete once that holder is known to be gone (a preempted VM)."""

    def __init__(self, folder, name: str, holder: str, advice: str):
        self.path = location(folder, "folder") / name
        self.holder, self.advice = holder, advice
        self._file = None
        self._object = False

    def acquire(self) -> None:
        if is_bucket(self.path):
            self._acquire_object()
            return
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

    def _acquire_object(self) -> None:
        mine = {"host": socket.gethostname(), "pid": os.getpid(),
                "since": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        for _ in range(2):
            if create_exclusively(self.path, json.dumps(mine).encode()):
                self._object = True
                return
            held = self._holder_of_object()
            if held.get("host") != mine["host"] or not isinstance(held.get("pid"), int) or running(held["pid"]):
                break
            self.path.unlink(missing_ok=True)  # left by a killed process of this host
        raise FolderInUse(f"{self.path.parent} is in use by {self.holder} (pid {held.get('pid', 'unknown')} on "
                          f"{held.get('host', 'an unknown host')} since {held.get('since', 'an unknown time')}); "
                          f"{self.advice}; if that process is gone, delete {self.path}")

    def _holder_of_object(self) -> dict:
        try:
            held = json.loads(self.path.read_text())
        except (OSError, ValueError):  # removed meanwhile, or not written by this class
            return {}
        return held if isinstance(held, dict) else {}

    def release(self) -> None:
        if self._object:
            self._object = False
            try:
                self.path.unlink(missing_ok=True)
            except Exception:  # noqa: BLE001 - the bucket unreachable: the lock stays, and is taken over as stale
                pass
        if self._file is not None:
            fcntl.flock(self._file, fcntl.LOCK_UN)
            self._file.close()
            self._file = None

    def __enter__(self) -> FolderLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
