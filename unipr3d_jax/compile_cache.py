"""The persistent compilation cache of users' runs: a compiled program is written to disk and a later run of the
same program on the same machine loads it instead of compiling again (the full seq5 train step takes minutes to
compile). The cache folder is per processor: JAX's cache key names the program, the versions and XLA's flags, but
not the CPU, and a program compiled for one CPU's instructions may not run on another sharing the folder. A cache
is trusted code: keep it in a folder only you can write to."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import jax
from jax.experimental.compilation_cache import compilation_cache

from unipr3d_jax.locations import is_bucket, location

DEFAULT_FOLDER = "~/.cache/unipr3d_jax/compiled"


def default_folder() -> str:
    """JAX's own variable when set, else the project's folder in the user's cache."""
    return os.environ.get("JAX_COMPILATION_CACHE_DIR") or DEFAULT_FOLDER


def processor_key() -> str:
    """Twelve hex digits naming this machine's processor model and instruction-set flags."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        import platform
        lines = [platform.processor(), platform.machine()]
    described = [line for line in lines if line.startswith(("model name", "flags"))][:2] or lines[:2]
    return hashlib.sha1("\n".join(described).encode()).hexdigest()[:12]


def enable(folder: str, setting: str) -> Path | None:
    """Compiled programs cached under `folder`/<processor key> (created; a local folder or a gs:// URL, which JAX's
    cache writes through epath too); "" turns the cache off. Returns the folder used."""
    if not isinstance(folder, str):
        raise ValueError(f"{setting}: expected a folder, or '' for no cache, got {folder!r}")
    if not folder:
        jax.config.update("jax_enable_compilation_cache", False)
        compilation_cache.reset_cache()
        return None
    path = location(folder, setting)
    path = (path if is_bucket(path) else path.expanduser()) / processor_key()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OSError(f"{setting}: cannot create the compilation cache {path} ({error}); set it to another folder, "
                      "or to '' for no cache") from error
    jax.config.update("jax_enable_compilation_cache", True)
    compilation_cache.set_cache_dir(os.fspath(path))
    compilation_cache.reset_cache()  # JAX opens its cache once: a folder set after earlier compiles takes effect
    return path
