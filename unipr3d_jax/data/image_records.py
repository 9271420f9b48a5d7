"""The images of a TFDS build (`unipr3d_jax.data.build_tfds`) read by their path relative to the dataset's root, as
the pipelines read files: record i of the build's one split holds the i-th line of `tables/paths.txt`, and
`tables/` holds the dataset's own tables, so the same readers build the same training sets from it."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from unipr3d_jax.cli import first_line
from unipr3d_jax.data.decode import check_model_size, decode_rgb, resize_rgb
from unipr3d_jax.data.records import DatasetError
from unipr3d_jax.locations import location, mirrored

TABLES = "tables"
PATHS_FILE = "paths.txt"
IMAGE_FILES_FILE = "image_files.sha256"  # the identity of the images a build read (`provenance.files_digest`)
SPLIT = "train"
# tensorflow_datasets resolves its lazy imports on first use, and two threads doing that at once deadlock (an import
# lock against functools.cached_property's one lock for all instances): grain's prefetch threads all start reading at
# once, so each process opens its build and reads its first record alone, under this lock.
_FIRST_USE = threading.Lock()


def import_tfds():
    """tensorflow_datasets, or an error naming the extra that installs it."""
    try:
        import tensorflow_datasets
    except ImportError as error:
        raise DatasetError("TFDS builds need tensorflow-datasets: pip install 'unipr3d-jax[tfds]'") from error
    return tensorflow_datasets


class RecordImages:
    """A TFDS build's images by relative path; opened lazily, so it pickles into grain's worker processes."""

    def __init__(self, directory):
        self.directory = mirrored(location(directory, "data.tfds_dir"), "data.tfds_dir")  # a bucket's: copied here
        if not (self.directory / "dataset_info.json").is_file() or not (self.tables_root / PATHS_FILE).is_file():
            raise DatasetError(f"{self.directory}: not a TFDS build of this project (expected dataset_info.json and "
                               f"{TABLES}/{PATHS_FILE}; build one with python -m unipr3d_jax.data.build_tfds)")
        self._source = self._index = self._shards = None

    @property
    def tables_root(self) -> Path:
        return self.directory / TABLES

    def __getstate__(self):
        return {"directory": self.directory, "_source": None, "_index": None, "_shards": None}

    def _paths(self) -> dict[str, int]:
        if self._index is None:
            paths = (self.tables_root / PATHS_FILE).read_text().splitlines()
            self._index = {path: i for i, path in enumerate(paths)}
        return self._index

    def _open(self):
        """The records of the build; tensorflow_datasets' first use runs in one thread at a time."""
        tfds = import_tfds()
        builder = tfds.builder_from_directory(str(self.directory))
        source = builder.as_data_source(SPLIT, decoders={"image": tfds.decode.SkipDecoding()})
        if len(source) != len(self._paths()):
            raise DatasetError(f"{self.directory}: {len(source)} records but {len(self._paths())} paths listed")
        split = builder.info.splits[SPLIT]
        self._shards = (np.cumsum(split.shard_lengths), list(split.filenames))
        return source

    def _record(self, index: int, path: str) -> dict:
        """Record `index`; each process opens the build and reads its first record alone, under `_FIRST_USE`
        (both resolve lazy imports), and every later read runs in parallel."""
        if self._source is None:
            with _FIRST_USE:
                if self._source is None:
                    source = self._open()
                    try:
                        return self._read(source, index, path)
                    finally:
                        self._source = source
        return self._read(self._source, index, path)

    def _read(self, source, index: int, path: str) -> dict:
        try:
            return source[index]
        except (RuntimeError, ValueError, OSError) as error:  # Riegeli's word for a damaged shard: RuntimeError
            ends, names = self._shards
            shard = self.directory / names[int(np.searchsorted(ends, index, side="right"))]
            raise DatasetError(f"{shard}: record {index} ({path}) of the TFDS build {self.directory} cannot be read "
                               f"({first_line(error)}); the shard is damaged: rebuild it (python -m unipr3d_jax.data.build_tfds)"
                               ) from error

    def has(self, path: str) -> bool:
        return path in self._paths()

    def image_bytes(self, path: str) -> bytes:
        index = self._paths().get(path)
        if index is None:
            raise DatasetError(f"{self.directory}: no record of {path}")
        record = self._record(index, path)
        if record["path"].decode() != path:
            raise DatasetError(f"{self.directory}: record {index} holds {record['path'].decode()}, not {path}; the "
                               "build is damaged")
        return record["image"]

    def load_rgb(self, path: str, size_hw: tuple[int, int], patch_size: int = 14) -> np.ndarray:
        """As `decode.load_rgb` reads a file: uint8 RGB at size_hw; a bad image is a DatasetError naming it."""
        check_model_size(size_hw, patch_size)
        rgb = decode_rgb(self.image_bytes(path), f"{self.directory}:{path}", min_side=patch_size)
        return resize_rgb(rgb, size_hw)
