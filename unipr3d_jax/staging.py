"""Outputs written beside their final name, then renamed into place: the staging path, and the removal of what a
killed or failed writer left there (a model directory, an export)."""

from __future__ import annotations

import glob
import os
import shutil
import time
from pathlib import Path


def staging_path(out: Path) -> Path:
    """`.<name>.partial-<pid>` beside `out`, empty. Staging folders of `out` whose process is no longer running on
    this machine (killed part way) are removed first, so a later write keeps nothing of them."""
    for left in out.parent.glob(f".{glob.escape(out.name)}.partial-*"):
        pid = left.name.rpartition(".partial-")[2].split("-")[0]
        if not pid.isdigit() or (int(pid) != os.getpid() and running(int(pid))):
            continue
        if left.is_dir():
            shutil.rmtree(left, ignore_errors=True)
        else:
            left.unlink(missing_ok=True)
    return out.parent / f".{out.name}.partial-{os.getpid()}"


def remove_staging(staging: Path, settle_s: float = 1.0, limit_s: float = 10.0) -> bool:
    """Removes the staging folder of a failed write, and again whenever something reappears in it within `settle_s`
    of a removal: writes still in flight in other threads when the failure was raised may land after it. False if it
    was still there after `limit_s`."""
    deadline = time.monotonic() + limit_s
    while True:
        shutil.rmtree(staging, ignore_errors=True)
        quiet_until = time.monotonic() + settle_s
        while not staging.exists() and time.monotonic() < quiet_until:
            time.sleep(0.02)
        if not staging.exists():
            return True
        if time.monotonic() > deadline:
            return False


def running(pid: int) -> bool:
    """Whether a process `pid` is running on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True
