"""Images of a query and its top matches in a row, each match bordered green (correct), red (wrong) or white
(unknown): what `eval.py --config.save_predictions` and the place search's `--visualize` write."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from unipr3d_jax.data.decode import read_rgb
from unipr3d_jax.locations import atomic_write

TILE_WH = (224, 168)
BORDER = 6
CORRECT, WRONG, UNKNOWN = (0, 200, 0), (220, 0, 0), (255, 255, 255)  # RGB


def border_colour(correct: bool | None) -> tuple[int, int, int]:
    return UNKNOWN if correct is None else CORRECT if correct else WRONG


def write_match_grid(path: Path, query_image: str, match_images: Sequence[str],
                     correct: Sequence[bool | None]) -> None:
    """Writes a JPEG: the query (white border), then each match with the border `correct` gives it."""
    import cv2

    tiles = []
    for source, verdict in zip([query_image, *match_images], [None, *correct]):
        tile = cv2.resize(read_rgb(source), TILE_WH, interpolation=cv2.INTER_AREA)
        tiles.append(cv2.copyMakeBorder(tile, BORDER, BORDER, BORDER, BORDER, cv2.BORDER_CONSTANT,
                                        value=border_colour(verdict)))
    encoded, jpeg = cv2.imencode(".jpg", np.concatenate(tiles, axis=1)[..., ::-1])
    if not encoded:
        raise OSError(f"{path}: cannot encode the image")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: f.write(jpeg.tobytes()))
