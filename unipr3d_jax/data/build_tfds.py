"""TFDS builders that write a training set's images as ArrayRecord shards, without TensorFlow, for grain.

    python -m unipr3d_jax.data.build_tfds gsv_cities --manual-dir /data/gsv_cities --data-dir /data/tfds
    python -m unipr3d_jax.data.build_tfds msls --manual-dir /data/msls --data-dir /data/tfds

The build lands in `<data-dir>/<dataset>/1.0.0/` (give that folder as `data.tfds_dir` with `data.source=tfds`).
Each record is one image: its bytes exactly as on disk (no re-encoding; the project's decoder reads them, as it reads
files), its path relative to the dataset root, and its table values. Records follow the sorted paths
(`tables/paths.txt`), and `tables/` keeps a copy of the dataset's own tables. The datasets cannot be downloaded
automatically: the manual dir is the dataset folder in its usual layout (docs/datasets.md). Users who have
TensorFlow can run the same builders with `tfds build` (it imports TensorFlow at start-up).

A `--data-dir gs://...` build is made in a local temporary folder (ArrayRecord writes local files only), then
uploaded file by file, its dataset_info.json last: a folder without it is no build (an upload stopped part way is
removed by the next build).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from unipr3d_jax.data.image_records import IMAGE_FILES_FILE, PATHS_FILE, TABLES, import_tfds
from unipr3d_jax.data.records import DatasetError
from unipr3d_jax.locations import files_under, is_bucket, location, remove_tree, upload
from unipr3d_jax.provenance import files_digest

DATASETS = ("gsv_cities", "msls")  # the keys of tfds_builders.BUILDERS
# What an earlier build is compared by: the images themselves are not read again.
COMPARED = "the same image paths, image sizes and modification times, and byte-identical tables"


def build(name: str, manual_dir, data_dir) -> tuple[Path, bool]:
    """Builds `name` from the dataset folder `manual_dir` under `data_dir`; returns the build's folder and whether it
    was built now (False: an earlier build of the same inputs, as `COMPARED` says, is there). An earlier build of
    other inputs is refused, naming what differs."""
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; choose from {list(DATASETS)}")
    manual_dir = Path(manual_dir)
    if not manual_dir.is_dir():
        raise DatasetError(f"{manual_dir}: the dataset folder does not exist")
    if not any(manual_dir.iterdir()):
        raise DatasetError(f"{manual_dir}: the dataset folder is empty (expected the layout of docs/datasets.md)")
    tfds = import_tfds()
    from unipr3d_jax.data.tfds_builders import BUILDERS

    data_dir = location(data_dir, "--data-dir")
    if is_bucket(data_dir):
        return _build_into_bucket(name, manual_dir, data_dir)
    builder = BUILDERS[name](data_dir=str(data_dir), file_format="array_record")
    target = Path(builder.data_path)
    if target.exists():
        differences = _differences(builder, manual_dir, target)
        if differences:
            raise DatasetError(f"{target}: built earlier from other contents ({'; '.join(differences)}); remove it "
                               "to rebuild, or give another --data-dir")
        return target, False
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=str(manual_dir)))
    return target, True


def _build_into_bucket(name: str, manual_dir: Path, data_dir) -> tuple[Path, bool]:
    from unipr3d_jax.data.tfds_builders import BUILDERS

    with tempfile.TemporaryDirectory(prefix="unipr3d-tfds-") as staging:
        builder = BUILDERS[name](data_dir=staging, file_format="array_record")
        local = Path(builder.data_path)
        target = data_dir / local.relative_to(staging)
        if (target / "dataset_info.json").is_file():
            differences = _differences(builder, manual_dir, target)
            if differences:
                raise DatasetError(f"{target}: built earlier from other contents ({'; '.join(differences)}); remove "
                                   "it to rebuild, or give another --data-dir")
            return target, False
        remove_tree(target)  # an upload stopped part way
        built, _ = build(name, manual_dir, staging)
        files = files_under(built)
        last = built / "dataset_info.json"
        for path in [p for p in files if p != last] + [last]:
            upload(path, target / path.relative_to(built))
    return target, True


def _differences(builder, manual_dir: Path, target: Path) -> list[str]:
    """What differs between the folder now and what the build at `target` was made from (`COMPARED`)."""
    rows, tables = builder.rows(manual_dir)
    paths = sorted(r["path"] for r in rows)
    stored_paths = target / TABLES / PATHS_FILE
    before = stored_paths.read_text().splitlines() if stored_paths.is_file() else []
    differences = []
    if len(paths) != len(before):
        differences.append(f"{len(before)} images then, {len(paths)} now")
    elif paths != before:
        differences.append("other image paths")
    else:
        stored_files = target / TABLES / IMAGE_FILES_FILE
        recorded = stored_files.read_text().strip() if stored_files.is_file() else "not recorded"
        if recorded != files_digest([[p] for p in paths], manual_dir):
            differences.append(f"image sizes or modification times ({TABLES}/{IMAGE_FILES_FILE}: {recorded})")
    for table in tables:
        copy = target / TABLES / table.relative_to(manual_dir)
        if not copy.is_file() or copy.read_bytes() != table.read_bytes():
            differences.append(f"{table.relative_to(manual_dir)} changed")
    return differences


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m unipr3d_jax.data.build_tfds", description=__doc__.split("\n")[0])
    parser.add_argument("dataset", choices=DATASETS)
    parser.add_argument("--manual-dir", required=True, help="the dataset folder, in its usual layout")
    parser.add_argument("--data-dir", required=True, help="where TFDS builds go (<data-dir>/<dataset>/<version>; a folder or gs://...)")
    args = parser.parse_args(argv)
    try:
        out, built = build(args.dataset, args.manual_dir, args.data_dir)
    except (ValueError, OSError) as error:  # DatasetError included: a missing image, table or column
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"{args.dataset}: {'built' if built else f'up to date (built earlier from {COMPARED})'} {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
