"""Soak test of the two-worker input pipeline: many times over, two fresh worker processes read a generated
GSV-Cities world (from the image folder and from its TFDS ArrayRecord build), the iterator is checkpointed after 3
batches, and a second pair of fresh workers resumed from that state must give the next 4 batches exactly. A read
that hangs ends the iteration through the pipeline's stall timeout and is counted, so the run always finishes.

    python benchmarks/worker_soak.py --iterations 30
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import report

from unipr3d_jax.data.build_tfds import build
from unipr3d_jax.data.gsv_cities import gsv_places
from unipr3d_jax.data.image_records import RecordImages
from unipr3d_jax.data.pipelines import InputStalled, gsv_batches, to_iterator
from unipr3d_jax.data.synthetic import write_gsv_cities

CITIES = ("Bangkok", "London")
SIZE = (56, 70)


def _take(iterator, count: int) -> list[dict]:
    return [next(iterator) for _ in range(count)]


def _resumes_exactly(batches, stall_timeout: float) -> bool:
    iterator = to_iterator(batches, workers=2, stall_timeout=stall_timeout)
    _take(iterator, 3)
    state = iterator.get_state()
    expected = _take(iterator, 4)
    del iterator  # its workers stop before the next pair starts
    resumed = to_iterator(batches, workers=2, stall_timeout=stall_timeout)
    resumed.set_state(state)
    return all(np.array_equal(a["images"], b["images"]) and np.array_equal(a["labels"], b["labels"])
               for a, b in zip(_take(resumed, 4), expected))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=30, help="per source")
    parser.add_argument("--stall-timeout", type=float, default=120.0, help="seconds before a read counts as hung")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "gsv"
        write_gsv_cities(folder, cities=CITIES, places=6, size_hw=(70, 98))
        built, _ = build("gsv_cities", folder, Path(tmp) / "tfds")
        places = gsv_places(folder, CITIES)
        for source, images in (("folder", folder), ("ArrayRecord", RecordImages(built))):
            batches = gsv_batches(places, images, SIZE, 1, seed=5).repeat(3)  # the workers never run dry
            exact = hung = 0
            start = time.perf_counter()
            for i in range(args.iterations):
                try:
                    exact += _resumes_exactly(batches, args.stall_timeout)
                except InputStalled as error:
                    hung += 1
                    print(f"{source} iteration {i}: {error}", file=sys.stderr)
            seconds = time.perf_counter() - start
            rows.append({"source": source, "iterations": args.iterations, "resumed_exactly": exact, "hung": hung,
                         "seconds": seconds, "seconds_per_iteration": seconds / args.iterations})
    report("worker_soak", rows, list(rows[0]))
    if any(r["resumed_exactly"] != r["iterations"] for r in rows):
        sys.exit(1)


if __name__ == "__main__":
    main()
