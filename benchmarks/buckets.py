"""What a bucket costs against a local disk, through the project's own paths (`unipr3d_jax.locations`), with the
bucket served by fake-gcs-server on 127.0.0.1 (tests/gcs_server.py): reading images as a folder of JPEGs and as
ArrayRecord shards (copied to the local mirror, then read there), proving a resumed descriptor pass, and saving and
restoring an Orbax checkpoint.

    python benchmarks/buckets.py --images 1000 --store-rows 2000 --checkpoint-mb 256

The server answers on loopback, so these numbers are the client's own cost per object and per byte; a real bucket
adds a round trip of milliseconds per request, which small objects pay once each.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent / "tests"))
from common import report
from gcs_server import running_server

from unipr3d_jax.locations import location, mirrored, upload
from unipr3d_jax.retrieval.store import open_store, prefix_digest

PHOTOS = Path(__file__).parent.parent.parent / "shared" / "images"
DESCRIPTOR_DIM = 17152
READERS = 16  # concurrent reads, as a prefetching input pipeline issues them


def _jpegs(count: int) -> list[bytes]:
    """`count` JPEGs at 640x480 (MSLS's size), re-encoded from the shared photos in turn."""
    import cv2

    photos = sorted(p for p in PHOTOS.rglob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    encoded = [cv2.imencode(".jpg", cv2.resize(cv2.imread(str(p)), (640, 480)), [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
               .tobytes() for p in photos]
    return [encoded[i % len(encoded)] for i in range(count)]


def _read_all(paths: list) -> float:
    """Seconds to read every file's bytes with READERS threads."""
    start = time.perf_counter()
    with ThreadPoolExecutor(READERS) as pool:
        total = sum(len(b) for b in pool.map(lambda p: p.read_bytes(), paths))
    assert total > 0
    return time.perf_counter() - start


def _image_rows(local: Path, bucket, jpegs: list[bytes]) -> list[dict]:
    from array_record.python.array_record_data_source import ArrayRecordDataSource
    from array_record.python.array_record_module import ArrayRecordWriter

    megabytes = sum(map(len, jpegs)) / 2**20
    rows = []
    for where, folder in (("local folder", local / "jpegs"), ("bucket folder", bucket / "jpegs")):
        folder.mkdir(parents=True, exist_ok=True)
        paths = [folder / f"{i:06d}.jpg" for i in range(len(jpegs))]
        with ThreadPoolExecutor(READERS) as pool:
            list(pool.map(lambda pair: pair[0].write_bytes(pair[1]), zip(paths, jpegs)))
        seconds = _read_all(paths)
        rows.append({"source": where, "images": len(jpegs), "MiB": megabytes, "seconds": seconds,
                     "images_per_s": len(jpegs) / seconds, "MiB_per_s": megabytes / seconds})
    shards = local / "shards"
    shards.mkdir()
    per_shard = -(-len(jpegs) // 4)
    for shard in range(4):
        writer = ArrayRecordWriter(str(shards / f"train.array_record-{shard:05d}-of-00004"), "group_size:1")
        for data in jpegs[shard * per_shard:(shard + 1) * per_shard]:
            writer.write(data)
        writer.close()
    for shard in sorted(shards.iterdir()):
        upload(shard, bucket / "shards" / shard.name)
    start = time.perf_counter()
    copy = mirrored(bucket / "shards", "benchmark")
    copied = time.perf_counter() - start
    source = ArrayRecordDataSource(sorted(str(p) for p in copy.iterdir() if not p.name.startswith(".")))
    start = time.perf_counter()
    with ThreadPoolExecutor(READERS) as pool:
        assert sum(len(r) for r in pool.map(source.__getitem__, range(len(source)))) > 0
    read = time.perf_counter() - start
    rows.append({"source": "bucket ArrayRecord (copy to the mirror)", "images": len(jpegs), "MiB": megabytes,
                 "seconds": copied, "images_per_s": len(jpegs) / copied, "MiB_per_s": megabytes / copied})
    rows.append({"source": "bucket ArrayRecord (read from the mirror)", "images": len(jpegs), "MiB": megabytes,
                 "seconds": read, "images_per_s": len(jpegs) / read, "MiB_per_s": megabytes / read})
    return rows


def _store_rows(local: Path, bucket, rows: int, batch: int) -> list[dict]:
    """A pass's store written batch by batch (a chunk object per batch in the bucket), then a resume's proof of it."""
    out = []
    descriptors = np.random.default_rng(0).standard_normal((rows, DESCRIPTOR_DIM)).astype(np.float16)
    for where, path in (("local store", local / "database.npy"), ("bucket store", bucket / "database.npy")):
        start = time.perf_counter()
        store = open_store(path, rows, DESCRIPTOR_DIM, np.float16)
        for first in range(0, rows, batch):
            store.append(descriptors[first:first + batch])
            store.flush()
        written = time.perf_counter() - start
        start = time.perf_counter()
        prefix_digest(path, rows)
        proved = time.perf_counter() - start
        out.append({"source": f"{where}: {rows} rows in batches of {batch}, written", "MiB": descriptors.nbytes / 2**20,
                    "seconds": written, "MiB_per_s": descriptors.nbytes / 2**20 / written})
        out.append({"source": f"{where}: proved on resume", "MiB": descriptors.nbytes / 2**20, "seconds": proved,
                    "MiB_per_s": descriptors.nbytes / 2**20 / proved})
    return out


def _checkpoint_rows(local: Path, bucket, megabytes: int) -> list[dict]:
    import orbax.checkpoint as ocp

    leaves = max(1, megabytes // 16)
    tree = {f"w{i}": np.full((4 * 2**20,), float(i), np.float32) for i in range(leaves)}  # 16 MiB each
    size = leaves * 16
    out = []
    for where, folder in (("local", local / "checkpoint"), ("bucket", bucket / "checkpoint")):
        checkpointer = ocp.StandardCheckpointer()
        start = time.perf_counter()
        checkpointer.save(folder, tree)
        checkpointer.wait_until_finished()
        saved = time.perf_counter() - start
        start = time.perf_counter()
        checkpointer.restore(folder)
        restored = time.perf_counter() - start
        out.append({"source": f"{where} Orbax checkpoint, saved", "MiB": size, "seconds": saved,
                    "MiB_per_s": size / saved})
        out.append({"source": f"{where} Orbax checkpoint, restored", "MiB": size, "seconds": restored,
                    "MiB_per_s": size / restored})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=1000)
    parser.add_argument("--store-rows", type=int, default=2000, help="descriptor rows (float16, 17,152 wide)")
    parser.add_argument("--batch", type=int, default=8, help="rows per flushed batch (a chunk object each)")
    parser.add_argument("--checkpoint-mb", type=int, default=256)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="unipr3d-buckets-") as scratch:
        scratch = Path(scratch)
        (scratch / "server").mkdir()
        with running_server(scratch / "server") as server:
            bucket = location(server.make_bucket("benchmark"))
            os.environ["UNIPR3D_BUCKET_CACHE"] = str(scratch / "mirror")
            rows = _image_rows(scratch, bucket, _jpegs(args.images))
            rows += _store_rows(scratch, bucket, args.store_rows, args.batch)
            rows += _checkpoint_rows(scratch, bucket, args.checkpoint_mb)
    report("buckets", rows, ["source", "images", "MiB", "seconds", "images_per_s", "MiB_per_s"])


if __name__ == "__main__":
    main()
