"""TFDS builders that write a training set's images as ArrayRecord shards, without TensorFlow, for grain.

    python -m unipr3d_jax.data.build_tfds gsv_cities --manual-dir /data/gsv_cities --data-dir /data/tfds
    python -m unipr3d_jax.data.build_tfds msls --manual-dir /data/msls --data-dir /data/tfds

The build lands in `<data-dir>/<dataset>/1.0.0/` (give that folder as `data.tfds_dir` with `data.source=tfds`).
Each record is one image: its bytes exactly as on disk (no re-encoding; the project's decoder reads them, as it reads
files), its path relative to the dataset root, and its table values. Records follow the sorted paths
(`tables/paths.txt`), and `tables/` keeps a copy of the dataset's own tables. The datasets cannot be downloaded
automatically: the manual dir is the dataset folder in its usual layout (docs/datasets.md). Users who have
TensorFlow can run the same builders with `tfds build` (it imports TensorFlow at start-up).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from unipr3d_jax.data.image_records import import_tfds
from unipr3d_jax.data.records import DatasetError

DATASETS = ("gsv_cities", "msls")  # the keys of tfds_builders.BUILDERS


def build(name: str, manual_dir, data_dir) -> Path:
    """Builds `name` from the dataset folder `manual_dir` under `data_dir`; returns the build's folder."""
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; choose from {list(DATASETS)}")
    if not Path(manual_dir).is_dir():
        raise DatasetError(f"{manual_dir}: the dataset folder does not exist")
    tfds = import_tfds()
    from unipr3d_jax.data.tfds_builders import BUILDERS

    builder = BUILDERS[name](data_dir=str(data_dir), file_format="array_record")
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=str(manual_dir)))
    return Path(builder.data_path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m unipr3d_jax.data.build_tfds", description=__doc__.split("\n")[0])
    parser.add_argument("dataset", choices=DATASETS)
    parser.add_argument("--manual-dir", required=True, help="the dataset folder, in its usual layout")
    parser.add_argument("--data-dir", required=True, help="where TFDS builds go (<data-dir>/<dataset>/<version>)")
    args = parser.parse_args(argv)
    try:
        out = build(args.dataset, args.manual_dir, args.data_dir)
    except (ValueError, OSError) as error:  # DatasetError included: a missing image, table or column
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"{args.dataset}: built {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
