"""Tiny fake datasets in the real on-disk formats of docs DATASETS.md, written by the tests."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from unipr3d_jax.data.synthetic import random_key, write_csv


def write_jpeg(path: Path, seed: int, size_hw=(48, 64)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.random.default_rng(seed).integers(0, 256, size_hw + (3,), dtype=np.uint8)
    assert cv2.imwrite(str(path), pixels)


def write_msls_folder(folder: Path, rows: list[dict], seed: int, with_positions: bool = True,
                      image_size=(48, 64)) -> list[str]:
    """rows: dicts with sequence, frame, x, y, pano, night, view, all; returns the keys in row order.

    The subtask columns are written in a shuffled order (readers must use names).
    """
    rng = np.random.default_rng(seed)
    keys = [random_key(rng) for _ in rows]
    write_csv(folder / "seq_info.csv", ["key", "sequence_key", "frame_number"],
              [[k, r["sequence"], r["frame"]] for k, r in zip(keys, rows)], True)
    subtasks = ["n2d", "all", "s2w", "w2s", "o2n", "n2o", "d2n"]
    write_csv(folder / "subtask_index.csv", ["key", *subtasks],
              [[k, *(r["all"] if s == "all" else False for s in subtasks)] for k, r in zip(keys, rows)], True)
    if with_positions:
        write_csv(folder / "postprocessed.csv",
                  ["key", "easting", "northing", "unique_cluster", "control_panel", "night", "view_direction"],
                  [[k, r["x"], r["y"], 0, False, r["night"], r["view"]] for k, r in zip(keys, rows)], True)
        write_csv(folder / "raw.csv", ["key", "lon", "lat", "ca", "captured_at", "pano"],
                  [[k, 12.5, 55.6, 90.0, 1466159349000, r["pano"]] for k, r in zip(keys, rows)], True)
    for i, k in enumerate(keys):
        write_jpeg(folder / "images" / f"{k}.jpg", seed * 1000 + i, image_size)
    return keys


def msls_rows(sequences: list[tuple[str, list[int], list[tuple[float, float]]]], pano=(), not_all=()) -> list[dict]:
    """Rows from (sequence key, frame numbers, positions); flags are sets of row positions."""
    rows = []
    for sequence, frames, positions in sequences:
        for frame, (x, y) in zip(frames, positions):
            i = len(rows)
            rows.append(dict(sequence=sequence, frame=frame, x=x, y=y, pano=i in pano, night=False,
                             view="Forward", all=i not in not_all))
    return rows


def vg_name(east: float, north: float, field7: str = "") -> str:
    """15 '@': [1] east, [2] north, [7] the pano id (the frame number in filtered Nordland)."""
    name = f"@{east:010.2f}@{north:010.2f}@10@S@037.70098@-122.49646@{field7}@@@@@@@@.jpg"
    assert name.count("@") == 15
    return name
