"""Images per second decoded and resized (Pillow bilinear to 392x518) by the training pipeline (`gsv_batches`, no
augmentation) from the image folder and from its TFDS ArrayRecord build, per number of decoding worker processes, on
a generated GSV-Cities world of 480x640 JPEGs; with the build's time and shard sizes. With 0 workers grain still
reads ahead with threads in the main process.

    python benchmarks/input_pipeline.py --images 2000 --workers 0 1 2
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import report

from unipr3d_jax.cli import image_size
from unipr3d_jax.data.build_tfds import build
from unipr3d_jax.data.gsv_cities import gsv_places
from unipr3d_jax.data.image_records import RecordImages
from unipr3d_jax.data.pipelines import gsv_batches, to_iterator
from unipr3d_jax.data.synthetic import write_gsv_cities

CITIES = ("Bangkok", "London")


def _images_per_s(places, images, size_hw, workers: int, places_per_batch: int) -> tuple[int, float]:
    batches = gsv_batches(places, images, size_hw, places_per_batch, augment=False)
    iterator = to_iterator(batches, workers=workers)
    next(iterator)  # worker start-up and the first batch are not counted
    start, count = time.perf_counter(), 0
    for batch in iterator:
        count += batch["images"].shape[0] * batch["images"].shape[1]
    seconds = time.perf_counter() - start
    del iterator  # stops the worker processes before their files are deleted
    return count, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=2000)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--places-per-batch", type=int, default=4, help="4 images each: 16 images per batch")
    parser.add_argument("--image-size", default="392x518")
    args = parser.parse_args()
    size_hw = image_size(args.image_size)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "gsv"
        write_gsv_cities(folder, cities=CITIES, places=args.images // (4 * len(CITIES)), size_hw=(480, 640),
                         workers=2)
        start = time.perf_counter()
        built, _ = build("gsv_cities", folder, Path(tmp) / "tfds")
        build_s = time.perf_counter() - start
        shards = sorted(built.glob("*.array_record-*"))
        folder_bytes = sum(p.stat().st_size for p in (folder / "Images").rglob("*.jpg"))
        shard_bytes = sum(p.stat().st_size for p in shards)
        places = gsv_places(folder, CITIES)
        for source, images in (("folder", folder), ("ArrayRecord", RecordImages(built))):
            for workers in args.workers:
                count, seconds = _images_per_s(places, images, size_hw, workers, args.places_per_batch)
                rows.append({"source": source, "workers": workers, "images": count, "target": args.image_size,
                             "seconds": seconds, "images_per_s": count / seconds, "build_s": build_s,
                             "shards": len(shards), "shard_MB": shard_bytes / 1e6, "jpeg_MB": folder_bytes / 1e6})
    report("input_pipeline", rows, list(rows[0]))


if __name__ == "__main__":
    main()
