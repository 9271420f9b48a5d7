"""A generated street world written in the real dataset formats, for demos and tests of the whole pipeline.

    python -m unipr3d_jax.data.synthetic OUT --format msls|gsv_cities|vg [--image-size 392x518]

Each city is a straight street between two rows of buildings, ray-cast in perspective: facades with their own
colours, window grids, shop signs and cornices, a road with lane markings, sidewalks and sky. The same street is
traversed several times under different conditions (day, dusk, night with lit windows, autumn and winter colours,
rain with fog and noise) with small lateral and heading changes, so that one place looks alike across traversals
while different places differ. Positions are metric (UTM-like easting/northing, one street per city).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from unipr3d_jax.cli import add_image_size, positive_int

STREET_HALF_WIDTH = 9.0  # facade to street centre, metres
SIDEWALK = 3.0
CAMERA_HEIGHT = 1.6
FLOOR, BAY = 3.0, 2.5  # window grid of the facades, metres


@dataclasses.dataclass(frozen=True)
class Condition:
    name: str
    brightness: float
    tint: tuple[float, float, float]
    night: bool = False
    fog_distance: float = 400.0  # metres at which fog reaches 63 %
    noise: float = 0.0  # pixel noise std, 8-bit levels
    snow: bool = False


CONDITIONS = {
    "day": Condition("day", 1.0, (1.0, 1.0, 1.0)),
    "dusk": Condition("dusk", 0.7, (1.1, 0.85, 0.75), fog_distance=250.0),
    "night": Condition("night", 0.35, (0.8, 0.85, 1.1), night=True, fog_distance=150.0, noise=6.0),
    "autumn": Condition("autumn", 0.95, (1.1, 0.95, 0.75)),
    "winter": Condition("winter", 1.05, (0.9, 0.95, 1.05), snow=True, fog_distance=200.0),
    "rain": Condition("rain", 0.75, (0.9, 0.95, 1.0), fog_distance=80.0, noise=10.0),
}


@dataclasses.dataclass(frozen=True)
class Street:
    """Buildings along both sides of a street of `length` metres: per side, sorted start positions and sizes."""

    length: float
    starts: tuple[np.ndarray, np.ndarray]  # left (y > 0) and right side
    heights: tuple[np.ndarray, np.ndarray]
    colours: tuple[np.ndarray, np.ndarray]  # (buildings, 3) in [0, 1]
    signs: tuple[np.ndarray, np.ndarray]  # (buildings, 3) shop-sign colour, or -1 for none

    @classmethod
    def random(cls, length: float, seed: int) -> Street:
        rng = np.random.default_rng(seed)
        sides = []
        for _ in range(2):
            widths = rng.uniform(7.0, 22.0, int(length / 7.0) + 2)
            starts = np.concatenate([[-30.0], -30.0 + np.cumsum(widths)])[:-1]
            n = len(starts)
            signs = np.where(rng.random((n, 1)) < 0.5, rng.uniform(0.1, 1.0, (n, 3)), -1.0)
            sides.append((starts, rng.uniform(6.0, 24.0, n), rng.uniform(0.15, 0.9, (n, 3)), signs))
        return cls(length, *(tuple(s[i] for s in sides) for i in range(4)))


def _hash(a, b):
    """Deterministic per-cell pseudo-random numbers in [0, 1) (which windows are lit)."""
    return np.modf(np.sin(a * 12.9898 + b * 78.233) * 43758.5453)[0] % 1.0


def _facade(street: Street, side: int, x, z, condition: Condition):
    index = np.clip(np.searchsorted(street.starts[side], x, side="right") - 1, 0, len(street.starts[side]) - 1)
    along = x - street.starts[side][index]
    colour = street.colours[side][index]
    bay, floor = np.floor(along / BAY), np.floor(z / FLOOR)
    is_window = ((along % BAY) > 0.6) & ((along % BAY) < 1.9) & ((z % FLOOR) > 0.9) & ((z % FLOOR) < 2.3) & (z > FLOOR)
    lit = _hash(bay + 31 * index, floor + 7 * side) < 0.4
    window = np.where((lit & condition.night)[:, None], [[1.0, 0.85, 0.45]], [[0.12, 0.16, 0.22]])
    colour = np.where(is_window[:, None], window, colour)
    sign = street.signs[side][index]
    has_sign = (sign[:, 0] >= 0) & (z > 2.2) & (z < 2.9) & (along > 1.0)
    colour = np.where(has_sign[:, None], sign, colour)
    cornice = np.abs(z - street.heights[side][index] + 0.4) < 0.4
    colour = np.where(cornice[:, None], colour * 0.6, colour)
    inside = z <= street.heights[side][index]
    return colour, inside


def _ground(x, y, condition: Condition):
    road = np.abs(y) < STREET_HALF_WIDTH - SIDEWALK
    colour = np.where(road[:, None], [[0.32, 0.32, 0.34]], [[0.62, 0.6, 0.56]])
    tiles = ~road & (((np.floor(x) + np.floor(y)) % 2) == 0)
    colour = np.where(tiles[:, None], colour * 0.9, colour)
    marking = (np.abs(y) < 0.12) & ((x % 6.0) < 3.0)
    colour = np.where(marking[:, None], [[0.9, 0.9, 0.85]], colour)
    if condition.snow:
        colour = 0.35 * colour + 0.65 * np.array([0.92, 0.94, 0.97])
    return colour


def render(street: Street, x: float, condition: Condition, size_hw=(392, 518), lateral: float = 0.0,
           yaw_deg: float = 0.0, seed: int = 0) -> np.ndarray:
    """uint8 RGB view from (x, lateral) at camera height, looking along the street (+x) turned by yaw."""
    height, width = size_hw
    focal = 0.8 * width
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    right, up = (u - width / 2 + 0.5) / focal, -(v - height / 2 + 0.5) / focal
    yaw = np.deg2rad(yaw_deg)
    dx = np.cos(yaw) + right * np.sin(yaw)
    dy = np.sin(yaw) - right * np.cos(yaw)
    dz = up
    t_ground = np.full((height, width), np.inf, np.float32)
    down = dz < 0
    t_ground[down] = -CAMERA_HEIGHT / dz[down]
    sky = np.array([0.55, 0.7, 0.92]) * (1 - 0.35 * (v / height))[..., None]
    colour = (sky if not condition.night else np.broadcast_to([0.04, 0.05, 0.1], sky.shape)).astype(np.float32)
    depth = np.full((height, width), 0.7 * condition.fog_distance, np.float32)  # the sky gets some fog too
    for side, wall_y in ((0, STREET_HALF_WIDTH), (1, -STREET_HALF_WIDTH)):
        toward = (dy > 1e-6) if side == 0 else (dy < -1e-6)
        t = (wall_y - lateral) / dy[toward]
        hit_z = CAMERA_HEIGHT + t * dz[toward]
        facade, inside = _facade(street, side, x + t * dx[toward], hit_z, condition)
        hit = inside & (hit_z >= 0) & (t < t_ground[toward])
        rows, cols = np.nonzero(toward)
        colour[rows[hit], cols[hit]], depth[rows[hit], cols[hit]] = facade[hit], t[hit]
        t_ground[rows[hit], cols[hit]] = np.inf  # a facade in front hides the ground
    ground = np.isfinite(t_ground)
    tg = t_ground[ground]
    colour[ground] = _ground(x + tg * dx[ground], lateral + tg * dy[ground], condition)
    depth[ground] = tg
    colour = colour * np.asarray(condition.tint) * condition.brightness
    fog = (1 - np.exp(-depth / condition.fog_distance))[..., None]
    fog_colour = np.array([0.5, 0.52, 0.56]) * condition.brightness
    colour = colour * (1 - fog) + fog_colour * fog
    image = colour * 255
    if condition.noise:
        image = image + np.random.default_rng(seed).normal(0, condition.noise, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class View:
    """One image to render and where it goes."""

    path: Path
    city: int
    x: float
    condition: str
    lateral: float
    yaw_deg: float
    seed: int


def _render_view(args):
    view, street, size_hw = args
    import cv2

    image = render(street, view.x, CONDITIONS[view.condition], size_hw, view.lateral, view.yaw_deg, view.seed)
    view.path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(view.path), image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90]):
        raise OSError(f"{view.path}: could not write")


def render_views(views: list[View], streets: list[Street], size_hw, workers: int) -> None:
    jobs = [(v, streets[v.city], tuple(size_hw)) for v in views]
    if workers <= 1:
        for job in tqdm(jobs, desc="rendering", unit="img"):
            _render_view(job)
        return
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(workers) as pool:
        for _ in tqdm(pool.map(_render_view, jobs, chunksize=8), total=len(jobs), desc="rendering", unit="img"):
            pass


def random_key(rng) -> str:
    """A 22-character Mapillary-like id."""
    alphabet = list("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_")
    return "".join(rng.choice(alphabet, 22))


def _utm(city: int, x: float) -> tuple[float, float]:
    """The street of city i runs east from its own origin; cities are 10 km apart."""
    return 500000.0 + 10000.0 * city + x, 6000000.0


def write_csv(path: Path, header: list[str], rows: list[list], index: bool = False) -> None:
    """A CSV with a header; `index` adds the unnamed leading row-number column MSLS files have."""
    import csv

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(([""] if index else []) + header)
        writer.writerows(([i] if index else []) + row for i, row in enumerate(rows))


def _traversal(rng, count: int, start: float, spacing: float, conditions: list[str], sequence_length: int,
               lateral: float, yaw: float):
    """(x, condition, lateral, yaw, sequence number) per frame; each sequence keeps one condition."""
    frames = []
    for i in range(count):
        sequence = i // sequence_length
        frames.append((start + spacing * i, conditions[sequence % len(conditions)], rng.uniform(-lateral, lateral),
                       rng.uniform(-yaw, yaw), sequence))
    return frames


def write_msls(out: Path, cities=("trondheim", "london", "cph", "sf"), frames: int = 120, spacing: float = 3.0,
               sequence_length: int = 30, size_hw=(392, 518), seed: int = 0, workers: int = 1) -> None:
    """train_val/<city>/{database,query}: a day traversal as the database, other conditions as queries."""
    from unipr3d_jax.data.msls import SUBTASKS

    rng = np.random.default_rng(seed)
    streets = [Street.random(frames * spacing + 60, seed + 100 + i) for i in range(len(cities))]
    views = []
    for c, city in enumerate(cities):
        for side, start, conditions, jitter in (("database", 0.0, ["day"], (0.3, 2.0)),
                                                ("query", 1.5, ["night", "autumn", "rain", "winter", "dusk"],
                                                 (0.6, 5.0))):
            folder = out / "train_val" / city / side
            traversal = _traversal(rng, frames, start, spacing, conditions, sequence_length, *jitter)
            sequence_keys = [random_key(rng) for _ in range(frames // sequence_length + 1)]
            keys = [random_key(rng) for _ in traversal]
            seq_rows, post_rows, raw_rows, subtask_rows = [], [], [], []
            for key, (x, condition, lateral, yaw, sequence) in zip(keys, traversal):
                east, north = _utm(c, x)
                seq_rows.append([key, sequence_keys[sequence], len(seq_rows)])
                post_rows.append([key, f"{east:.2f}", f"{north + lateral:.2f}", sequence, False,
                                  condition == "night", "Forward"])
                raw_rows.append([key, 10.0 + east / 1e5, 55.0 + north / 1e7, f"{90 + yaw:.1f}",
                                 1466159349000 + 1000 * len(raw_rows), False])
                subtask_rows.append([key, *(name == "all" for name in SUBTASKS)])
                views.append(View(folder / "images" / f"{key}.jpg", c, x, condition, lateral, yaw, len(views)))
            write_csv(folder / "seq_info.csv", ["key", "sequence_key", "frame_number"], seq_rows, index=True)
            write_csv(folder / "postprocessed.csv", ["key", "easting", "northing", "unique_cluster",
                                                      "control_panel", "night", "view_direction"], post_rows, True)
            write_csv(folder / "raw.csv", ["key", "lon", "lat", "ca", "captured_at", "pano"], raw_rows, True)
            write_csv(folder / "subtask_index.csv", ["key", *SUBTASKS], subtask_rows, True)
    render_views(views, streets, size_hw, workers)


def write_gsv_cities(out: Path, cities=("Bangkok", "London"), places: int = 20, images_per_place: int = 4,
                     size_hw=(392, 518), seed: int = 0, workers: int = 1) -> None:
    """Dataframes/<City>.csv and Images/<City>/<name formed from the row>: places 100 m apart along the street,
    each seen under different conditions and viewpoints."""
    from unipr3d_jax.data.gsv_cities import COLUMNS, image_name

    rng = np.random.default_rng(seed)
    streets = [Street.random(places * 100.0 + 60, seed + 200 + i) for i in range(len(cities))]
    names, views = list(CONDITIONS), []
    for c, city in enumerate(cities):
        rows = []
        for place in range(places):
            for k in range(images_per_place):
                x = 100.0 * place + rng.uniform(-2, 2)
                east, north = _utm(c, x)
                lat, lon = round(north / 111000.0, 6), round(east / 70000.0, 7)
                row = [place, 2010 + k, 1 + (place + k) % 12, int(rng.integers(0, 360)), city, lat, lon,
                       random_key(rng)]
                rows.append([*row[:5], repr(lat), repr(lon), row[7]])
                views.append(View(out / "Images" / city / image_name(city, *row[:4], lat, lon, row[7]), c, x,
                                  names[(place + k) % len(names)], rng.uniform(-1, 1), rng.uniform(-10, 10),
                                  len(views)))
        write_csv(out / "Dataframes" / f"{city}.csv", list(COLUMNS), rows, index=False)
    render_views(views, streets, size_hw, workers)


def write_vg(out: Path, database: int = 100, queries: int = 30, spacing: float = 5.0, size_hw=(392, 518),
             seed: int = 0, workers: int = 1) -> None:
    """images/test/{database,queries} in the "@" format: a day database, queries under other conditions."""
    rng = np.random.default_rng(seed)
    streets = [Street.random(database * spacing + 60, seed + 300)]
    query_conditions = [c for c in CONDITIONS if c != "day"]
    views = []
    for folder, count, step, offset, conditions in (("database", database, spacing, 0.0, ["day"]),
                                                    ("queries", queries, database * spacing / queries, 2.0,
                                                     query_conditions)):
        for i in range(count):
            x = offset + step * i
            east, north = _utm(0, x)
            name = f"@{east:010.2f}@{north:010.2f}@33@U@055.00000@0010.00000@{random_key(rng)}@@@@@@@@.jpg"
            views.append(View(out / "images" / "test" / folder / name, 0, x, conditions[i % len(conditions)],
                              rng.uniform(-0.5, 0.5), rng.uniform(-5, 5), len(views)))
    render_views(views, streets, size_hw, workers)


def main(argv=None) -> int:
    import os

    parser = argparse.ArgumentParser(prog="python -m unipr3d_jax.data.synthetic", description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--format", choices=["msls", "gsv_cities", "vg"], required=True)
    add_image_size(parser, (392, 518), "rendered images'")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1)
    args = parser.parse_args(argv)
    if args.out.exists() and any(args.out.iterdir()):
        print(f"error: {args.out} exists and is not empty", file=sys.stderr)
        return 1
    writer = {"msls": write_msls, "gsv_cities": write_gsv_cities, "vg": write_vg}[args.format]
    try:
        writer(args.out, size_hw=args.image_size, seed=args.seed, workers=args.workers)
    except OSError as error:  # a full or read-only disk
        print(f"error: cannot write the world to {args.out} ({error})", file=sys.stderr)
        return 1
    print(f"wrote a {args.format} street world to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
