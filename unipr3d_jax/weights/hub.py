"""Checkpoints named `hf://owner/name[/file]` come from the Hugging Face Hub through `huggingface_hub` (the `hub`
extra): downloaded once into its cache, read from the cache offline (`HF_HUB_OFFLINE=1`). `file` defaults to
model.safetensors, the file `facebook/VGGT-1B` holds (the released UniPR-3D checkpoints are files of
`dtc111/UniPR-3D`: name them). A cached file is checked against the digest its blob is named by (sha256 for
files in Git LFS, Git's blob sha1 for the others) every time it is used: bytes that changed on disk with their size
and modification time kept (bit rot) are found too. That reads the file once more: about 4.2 s for VGGT-1B's 5 GB
here (docs/reliability.md)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from unipr3d_jax.locations import is_bucket, location
from unipr3d_jax.provenance import content_digest

HUB_PREFIX = "hf://"
DEFAULT_FILE = "model.safetensors"


def checkpoint_path(src: str | os.PathLike) -> Path:
    """A readable location of a checkpoint: `src` itself (a local path, or a model directory in a bucket), or the
    cached copy of an hf:// file (downloaded if needed)."""
    text = os.fspath(src)
    if not text.startswith(HUB_PREFIX):
        path = location(src, "checkpoint")
        if is_bucket(path) and not path.is_dir():
            raise ValueError(f"{text}: a checkpoint file is read from a local disk or the Hub; in a bucket, model "
                             "directories are read (convert it into one, or copy the file out of the bucket)")
        return path
    parts = text[len(HUB_PREFIX):].split("/")
    if len(parts) < 2 or not all(parts):
        raise ValueError(f"{text}: expected hf://owner/name or hf://owner/name/path/in/repo")
    repo_id, filename = "/".join(parts[:2]), "/".join(parts[2:]) or DEFAULT_FILE
    try:
        import huggingface_hub
        from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError
    except ImportError:
        raise ValueError(f"{text}: hf:// checkpoints need huggingface_hub: pip install 'unipr3d-jax[hub]'") from None
    try:
        path = Path(huggingface_hub.hf_hub_download(repo_id, filename))
    except LocalEntryNotFoundError as error:
        raise ValueError(f"{text}: {filename} of {repo_id} is not in the Hugging Face cache and cannot be "
                         f"downloaded now (offline: HF_HUB_OFFLINE, or no network): {error}") from None
    except HfHubHTTPError as error:
        raise ValueError(f"{text}: the Hugging Face Hub refused {filename} of {repo_id}: {error}") from None
    check_blob(path, f"{filename} of {repo_id}")
    return path


def check_blob(path: Path, what: str) -> None:
    """Refuses a cached file whose content does not hash to its blob's name."""
    blob = path.resolve()
    if len(blob.name) == 64:
        digest, kind = hashlib.sha256(), "sha256"
    elif len(blob.name) == 40:
        digest, kind = hashlib.sha1(f"blob {blob.stat().st_size}\0".encode()), "Git blob sha1"
    else:
        raise ValueError(f"{blob}: the cached blob of {what} is not named by a digest, so it cannot be checked")
    found = content_digest(blob, digest)
    if found != blob.name:
        raise ValueError(f"{blob}: the cached copy of {what} is damaged (its {kind} is {found}, not the one its "
                         "blob is named by); delete it to download it again")
