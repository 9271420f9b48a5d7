"""Images per second decoded and resized (Pillow-equivalent bilinear to 392x518) by the inference engine's loader, per
number of decoding worker processes, on a generated street world of 480x640 JPEGs (MSLS's image size). With 0
workers grain still reads ahead with threads in the main process.

    python benchmarks/input_pipeline.py --images 400 --workers 0 1 2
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
from unipr3d_jax.data.pipelines import LoadFrames, to_iterator
from unipr3d_jax.data.synthetic import write_vg
from unipr3d_jax.inference import loaded_batches, plan_batches
from unipr3d_jax.data.vg_format import vg_places


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=400)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--image-size", default="392x518")
    args = parser.parse_args()
    size_hw = image_size(args.image_size)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        write_vg(Path(tmp), database=args.images, queries=1, size_hw=(480, 640), workers=2)
        places = vg_places(tmp)
        for workers in args.workers:
            plan = plan_batches(len(places.database), args.batch_size)
            batches = loaded_batches(plan, places.database, LoadFrames(places.root, size_hw), args.batch_size)
            iterator = to_iterator(batches, workers=workers)
            next(iterator)  # worker start-up and the first batch are not counted
            start, count = time.perf_counter(), 0
            for batch, _ in zip(plan[1:], iterator):
                count += batch.count
            seconds = time.perf_counter() - start
            del iterator  # stops the worker processes before their files are deleted
            rows.append({"workers": workers, "images": count, "source": "480x640 JPEG", "target": args.image_size,
                         "batch": args.batch_size, "seconds": seconds, "images_per_s": count / seconds})
    report("input_pipeline", rows, list(rows[0]))


if __name__ == "__main__":
    main()
