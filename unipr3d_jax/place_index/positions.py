"""Where a place index's images were taken: from a CSV, or from "@"-format file names."""

from __future__ import annotations

import math
from pathlib import Path

from unipr3d_jax.data.records import DatasetError
from unipr3d_jax.data.tables import as_numbers, read_csv
from unipr3d_jax.data.vg_format import VG_NAME_FIELDS, utm_of
from unipr3d_jax.locations import location

EARTH_RADIUS = 6371000.0


def read_positions(path: Path) -> dict[str, tuple[float, float]]:
    """`name,x,y` in metres or `name,lat,lon` in degrees (projected to local metres) per image file name; a value
    that is not a finite number is refused naming its row."""
    header = read_csv(path, ("name",))
    if not header["name"]:
        raise DatasetError(f"{path}: no rows")
    if {"x", "y"} <= set(header):
        xs, ys = (as_numbers(header[c], path, c) for c in ("x", "y"))
        return dict(zip(header["name"], zip(xs, ys)))
    if {"lat", "lon"} <= set(header):
        lats, lons = (as_numbers(header[c], path, c) for c in ("lat", "lon"))
        scale = EARTH_RADIUS * math.cos(math.radians(lats[0]))
        return {name: (math.radians(lon) * scale, math.radians(lat) * EARTH_RADIUS)
                for name, lat, lon in zip(header["name"], lats, lons)}
    raise DatasetError(f"{path}: expected columns name,x,y (metres) or name,lat,lon (degrees), got {sorted(header)}")


def positions_of(frames: list[Path], csv: str | None) -> dict[str, tuple[float, float]]:
    """Positions by image name: from the CSV when one is given, else the UTM in "@"-format file names when every
    frame has one (unipr3d_jax.data.vg_format), else none."""
    if csv:
        return read_positions(location(csv, "--positions"))
    if not all(len(f.name.split("@")) == VG_NAME_FIELDS for f in frames):
        return {}
    return {f.name: tuple(xy) for f, xy in zip(frames, utm_of([str(f) for f in frames]).tolist())}


def item_position(item, positions):
    """The position of an item's anchor frame, or None."""
    return positions.get(Path(item[0]).name) if positions else None
