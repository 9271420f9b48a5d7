"""The TFDS builders behind `python -m unipr3d_jax.data.build_tfds`: one record per image of a training set, its bytes
as on disk, its path and its table values (the tfds extra; imported by `build_tfds.build` once tensorflow-datasets is
known to be there)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds

from unipr3d_jax.data import gsv_cities, msls
from unipr3d_jax.data.image_records import IMAGE_FILES_FILE, PATHS_FILE, SPLIT, TABLES
from unipr3d_jax.data.records import DatasetError
from unipr3d_jax.provenance import files_digest


class _ImageRecords(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """One record per image of the dataset folder given as the manual dir: "image" (its bytes), "path" and the
    fields `rows` gives, in the order of the paths; `tables/` gets the tables `rows` read."""

    VERSION = tfds.core.Version("1.0.0")
    FIELDS: dict = {}

    def rows(self, root: Path) -> tuple[list[dict], list[Path]]:
        """(every image's {"path", **FIELDS}, the table files read), after the project's reader has checked them."""
        raise NotImplementedError

    def _info(self):
        features = tfds.features.FeaturesDict({"image": tfds.features.Image(encoding_format="jpeg"),
                                               "path": tfds.features.Text(), **self.FIELDS})
        return tfds.core.DatasetInfo(builder=self, description=self.__doc__, features=features,
                                     disable_shuffling=True)  # record order = tables/paths.txt

    def _split_generators(self, dl_manager):
        root = Path(dl_manager.manual_dir)
        rows, tables = self.rows(root)
        rows = sorted(rows, key=lambda r: r["path"])
        build = Path(self.data_path)  # the folder being written, renamed into place when the build completes
        for table in tables:
            target = build / TABLES / table.relative_to(root)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(table, target)
        (build / TABLES / PATHS_FILE).write_text("".join(f"{r['path']}\n" for r in rows))
        (build / TABLES / IMAGE_FILES_FILE).write_text(files_digest([[r["path"]] for r in rows], root) + "\n")
        return {SPLIT: self._generate_examples(root, rows)}

    def _generate_examples(self, root: Path, rows: list[dict]):
        for index, row in enumerate(rows):
            yield index, {"image": (root / row["path"]).read_bytes(), **{k: row[k] for k in ("path", *self.FIELDS)}}


class GsvCities(_ImageRecords):
    """GSV-Cities: Dataframes/<City>.csv and Images/<city_id>/..., every city whose table is present."""

    MANUAL_DOWNLOAD_INSTRUCTIONS = "The GSV-Cities folder: Dataframes/<City>.csv and Images/<city_id>/*.jpg."
    FIELDS = {"city_id": tfds.features.Text(), "place_id": np.int64, "year": np.int64, "month": np.int64,
              "lat": np.float64, "lon": np.float64}

    def rows(self, root: Path):
        cities = sorted(p.stem for p in (root / "Dataframes").glob("*.csv"))
        if not cities:
            raise DatasetError(f"{root / 'Dataframes'}: no <City>.csv tables")
        gsv_cities.gsv_places(root, cities, min_images=1)  # every image there, none listed twice
        return ([row for city in cities for row in gsv_cities.city_rows(root, city)],
                [root / "Dataframes" / f"{city}.csv" for city in cities])


class Msls(_ImageRecords):
    """MSLS's train_val split (the training cities and the validation cities cph and sf): one record per frame, the
    sequence and position fields with it; the sampler itself reads the copied tables."""

    MANUAL_DOWNLOAD_INSTRUCTIONS = "The MSLS folder: train_val/<city>/{database,query}/ with images/ and the CSVs."
    FIELDS = {"city": tfds.features.Text(), "side": tfds.features.Text(), "key": tfds.features.Text(),
              "sequence_key": tfds.features.Text(), "frame_number": np.int64, "easting": np.float64,
              "northing": np.float64, "panorama": np.bool_}
    TABLE_FILES = ("seq_info.csv", "subtask_index.csv", "postprocessed.csv", "raw.csv")

    def rows(self, root: Path):
        split = root / "train_val"
        cities = sorted(p.name for p in split.iterdir() if p.is_dir()) if split.is_dir() else []
        if not cities:
            raise DatasetError(f"{split}: no city folders")
        rows, tables = [], []
        for city in cities:
            for side in ("database", "query"):
                relative = f"train_val/{city}/{side}"
                folder = msls.read_folder(root, relative)
                tables += [root / relative / name for name in self.TABLE_FILES]
                rows += [{"path": folder.path(i), "city": city, "side": side, "key": key,
                          "sequence_key": folder.sequence_keys[i], "frame_number": folder.frame_numbers[i],
                          "easting": folder.xy[i, 0], "northing": folder.xy[i, 1], "panorama": folder.pano[i]}
                         for i, key in enumerate(folder.keys)]
        return rows, tables


BUILDERS = {"gsv_cities": GsvCities, "msls": Msls}
