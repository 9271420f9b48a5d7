"""Where a user's files are: a local path, or a Cloud Storage URL (`gs://bucket/...`) read and written through
etils' `epath` (the path type Orbax and TFDS use), and what a bucket cannot do done its own way.

A local location is a `pathlib.Path`, so memory maps, `flock` and atomic renames work on it as before; a `gs://`
location is an `epath.Path` with the same methods, backed by gcsfs. A bucket has no rename: a file is written
atomically as one object upload (Cloud Storage shows an object whole or not at all), and a lock is an object
created only if it does not exist (`ifGenerationMatch=0`). Any other `scheme://` is refused naming it, so nothing
ever writes a local folder called `gs:`.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np

BUCKET_SCHEMES = ("gs",)
CACHE_VARIABLE, DEFAULT_CACHE = "UNIPR3D_BUCKET_CACHE", "~/.cache/unipr3d_jax/buckets"
_SCHEME = re.compile(r"([A-Za-z][A-Za-z0-9+.-]*):/")  # "gs://b" and "gs:/b", the second made by pathlib of the first


class LocationError(ValueError):
    """A location no storage handles; the message names the argument and the URL."""


def location(value: str | os.PathLike, what: str = "path"):
    """The local `Path` or bucket `epath.Path` that `value` names; `what` names the argument in a refusal."""
    if not isinstance(value, (str, os.PathLike)):
        raise LocationError(f"{what}: expected a path or a gs:// URL, got {type(value).__name__} {value!r}")
    if not isinstance(value, Path) and is_bucket(value):
        return value
    text = os.fspath(value)
    scheme = _SCHEME.match(text)
    if scheme is None:
        return Path(text)
    name = scheme.group(1).lower()
    if name in BUCKET_SCHEMES and text.startswith(f"{scheme.group(1)}://"):
        import importlib.util

        from etils import epath

        if importlib.util.find_spec("gcsfs") is None:
            raise LocationError(f"{what}: {text}: gs:// locations need gcsfs: pip install 'unipr3d-jax[gcs]'")
        _check_bucket(text[len("gs://"):].split("/")[0], what, text)
        return epath.Path(text)
    raise LocationError(f"{what}: {text}: no storage here handles {name}:{'//' if '://' in text else '/'} "
                        f"locations; give a local path or a gs://bucket/... URL")


_BUCKETS_SEEN: set[str] = set()


def _check_bucket(bucket: str, what: str, text: str) -> None:
    """Refuses, once per bucket and process, a bucket URL without credentials or whose bucket does not exist
    (gcsfs would fall back to anonymous access, and write nothing only after a minute of retries)."""
    if bucket in _BUCKETS_SEEN:
        return
    if "STORAGE_EMULATOR_HOST" not in os.environ:  # an emulator takes any request
        import google.auth
        from google.auth.exceptions import DefaultCredentialsError

        try:
            google.auth.default()
        except DefaultCredentialsError as error:
            raise LocationError(f"{what}: {text}: no Google Cloud credentials ({str(error).splitlines()[0]}); "
                                "run `gcloud auth application-default login` or set GOOGLE_APPLICATION_CREDENTIALS"
                                ) from None
    filesystem, _ = _filesystem(f"gs://{bucket}")
    try:
        exists = filesystem.exists(bucket)
    except OSError as error:
        raise LocationError(f"{what}: {text}: the bucket {bucket} cannot be reached ({error})") from None
    if not exists:
        raise LocationError(f"{what}: {text}: the bucket {bucket} does not exist (or these credentials cannot see it)")
    _BUCKETS_SEEN.add(bucket)


def under(root, name: str):
    """The file `name` names relative to `root` (a location), or by itself where it is a URL."""
    return location(name, "file") if _SCHEME.match(name) else location(root, "root") / name


def is_bucket(path) -> bool:
    """Whether `path` is in a bucket (an `epath.Path` of a bucket URL)."""
    return not isinstance(path, Path) and type(path).__module__.startswith("etils.") and "://" in os.fspath(path)


def absolute(path):
    """A local path made absolute; a bucket URL is already."""
    return path if is_bucket(path) else Path(path).absolute()


def atomic_write(path, write) -> None:
    """Writes a file with `write(binary_file)` so that a kill at any point leaves the old file or the new one:
    locally beside it, synced and renamed over it; in a bucket to a local temporary file, then uploaded as one
    object (a failed `write` uploads nothing)."""
    if is_bucket(path):
        with tempfile.NamedTemporaryFile(prefix=f".{path.name}.") as staging:
            write(staging)
            staging.flush()
            upload(staging.name, path)
        return
    path = Path(path)
    staging = path.with_name(f"{path.name}.partial-{os.getpid()}")
    try:
        with open(staging, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(staging, path)
    except BaseException:
        staging.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def local_file(path):
    """A local file holding `path`'s bytes while the block runs: `path` itself, or a bucket object's download (for
    readers that need a file name: safetensors, faiss)."""
    if not is_bucket(path):
        yield Path(path)
        return
    with tempfile.TemporaryDirectory(prefix="unipr3d-download-") as folder:
        local = Path(folder) / path.name
        filesystem, key = _filesystem(path)
        try:
            filesystem.get_file(key, os.fspath(local))
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no such object") from None
        yield local


def load_array(path) -> np.ndarray:
    """A `.npy` file: memory-mapped where it is local, read whole from a bucket."""
    if not is_bucket(path):
        return np.load(path, mmap_mode="r")
    with path.open("rb") as f:
        return np.load(f)


def files_under(folder) -> list:
    """Every file in `folder` and its subfolders, sorted (in a bucket: one listing of the prefix)."""
    if not is_bucket(folder):
        return sorted(p for p in Path(folder).rglob("*") if p.is_file())
    filesystem, key = _filesystem(folder)
    return sorted(folder / os.path.relpath(found, key) for found in filesystem.find(key))


def remove_tree(folder) -> None:
    """Removes a folder and everything in it, if it is there."""
    if not is_bucket(folder):
        shutil.rmtree(folder, ignore_errors=True)
        return
    filesystem, key = _filesystem(folder)
    found = filesystem.find(key)
    if found:
        filesystem.rm(found)


def size_of(path) -> int:
    """A file's size in bytes."""
    if not is_bucket(path):
        return os.stat(path).st_size
    filesystem, key = _filesystem(path)
    return int(filesystem.info(key)["size"])


def file_identity(path) -> str:
    """What changes when a file is replaced: its size and modification time (ns), or in a bucket its size and the
    object's generation (a new one at every write). FileNotFoundError naming a missing file."""
    if not is_bucket(path):
        stat = os.stat(path)
        return f"{stat.st_size}\0{stat.st_mtime_ns}"
    filesystem, key = _filesystem(path)
    try:
        info = filesystem.info(key)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such object") from None
    return _object_identity(info)


def _object_identity(info: dict) -> str:
    return f"{info['size']}\0{info.get('generation', info.get('mtime'))}"


def upload(local: str | os.PathLike, path) -> None:
    """Copies a local file to the bucket object `path`, which shows the old object until the upload completes; an
    OSError naming the object where the upload fails (a server gone: after gcsfs's retries, about 30 s)."""
    filesystem, key = _filesystem(path)
    try:
        filesystem.put_file(os.fspath(local), key)
    except Exception as error:  # noqa: BLE001 - aiohttp, google-auth and gcsfs raise their own types
        raise _not_written(path, error) from error


def _not_written(path, error: BaseException) -> OSError:
    return OSError(f"{path}: not written ({type(error).__name__}: {(str(error).splitlines() or [''])[0]})")


def _filesystem(path):
    import fsspec

    return fsspec.core.url_to_fs(os.fspath(path))


def mirrored(folder, what: str) -> Path:
    """A local copy of a bucket folder, for readers that open local files only (ArrayRecord's): kept under
    $UNIPR3D_BUCKET_CACHE (default ~/.cache/unipr3d_jax/buckets) by bucket and path, each file downloaded again only
    when its object's size or generation changed. A local folder is returned as it is."""
    if not is_bucket(folder):
        return Path(folder)
    filesystem, key = _filesystem(folder)
    cache = Path(os.environ.get(CACHE_VARIABLE, DEFAULT_CACHE)).expanduser() / key
    found = filesystem.find(key, detail=True)
    if not found:
        raise FileNotFoundError(f"{what}: {folder}: no objects there")
    from tqdm import tqdm

    for name, info in tqdm(sorted(found.items()), desc=f"copying {folder}", unit="file", leave=False):
        local = cache / os.path.relpath(name, key)
        identity = _object_identity(info)
        stamp = local.with_name(f".{local.name}.identity")
        if local.is_file() and stamp.is_file() and stamp.read_text() == identity:
            continue
        local.parent.mkdir(parents=True, exist_ok=True)
        staging = local.with_name(f".{local.name}.partial-{os.getpid()}")
        filesystem.get_file(name, os.fspath(staging))
        os.replace(staging, local)
        stamp.write_text(identity)
    return cache


def create_exclusively(path, data: bytes) -> bool:
    """Creates the bucket object `path` holding `data` only if no object has that name (a conditional upload,
    `ifGenerationMatch=0`, decided by Cloud Storage itself): False where one exists."""
    filesystem, key = _filesystem(path)
    try:
        filesystem.pipe(key, data, mode="create")
    except FileExistsError:
        return False
    except Exception as error:  # noqa: BLE001 - as in `upload`
        raise _not_written(path, error) from error
    return True
