"""GSV-Cities (single-frame training): Dataframes/<City>.csv and Images/<city_id>/<name formed from the row>."""

from __future__ import annotations

from pathlib import Path

from unipr3d_jax.data.records import DatasetError, check_inside_root
from unipr3d_jax.data.tables import as_numbers, read_csv

TRAIN_CITIES = ("Bangkok", "BuenosAires", "LosAngeles", "MexicoCity", "OSL", "Rome", "Barcelona", "Chicago",
                "Madrid", "Miami", "Phoenix", "TRT", "Boston", "Lisbon", "Medellin", "Minneapolis", "PRG",
                "WashingtonDC", "Brussels", "London", "Melbourne", "Osaka", "PRS")
COLUMNS = ("place_id", "year", "month", "northdeg", "city_id", "lat", "lon", "panoid")
CITY_ID_STRIDE = 10 ** 5  # city i's place ids are offset by i * 10^5 so they stay unique


def image_name(city_id: str, place_id: int, year: int, month: int, northdeg: int, lat: float, lon: float,
               panoid: str) -> str:
    """The file name of one row; lat/lon appear as Python's shortest float repr, as the reference forms them."""
    return (f"{city_id}_{place_id % CITY_ID_STRIDE:07d}_{year:04d}_{month:02d}_{northdeg:03d}_{lat!r}_{lon!r}_"
            f"{panoid}.jpg")


def gsv_places(root, cities=TRAIN_CITIES, min_images: int = 4) -> dict[int, list[str]]:
    """Place id -> image paths (relative to root) of every place with at least `min_images` images."""
    root = Path(root)
    places: dict[int, list[str]] = {}
    seen: dict[str, str] = {}
    for index, city in enumerate(cities):
        path = root / "Dataframes" / f"{city}.csv"
        table = read_csv(path, COLUMNS)
        ints = {c: as_numbers(table[c], path, c, int) for c in ("place_id", "year", "month", "northdeg")}
        floats = {c: as_numbers(table[c], path, c, float) for c in ("lat", "lon")}
        for row in range(len(table["place_id"])):
            name = image_name(table["city_id"][row], ints["place_id"][row], ints["year"][row], ints["month"][row],
                              ints["northdeg"][row], floats["lat"][row], floats["lon"][row], table["panoid"][row])
            relative = f"Images/{table['city_id'][row]}/{name}"
            check_inside_root(relative, path, row)
            if not (root / relative).is_file():
                raise DatasetError(f"{path}: row {row} names {relative}, which does not exist")
            if relative in seen:
                raise DatasetError(f"{path}: row {row} names {relative} again (first in {seen[relative]}); a "
                                   "duplicated row would weigh that image twice")
            seen[relative] = f"{path.name} row {row}"
            places.setdefault(ints["place_id"][row] + index * CITY_ID_STRIDE, []).append(relative)
    return {place: paths for place, paths in places.items() if len(paths) >= min_images}
