"""What proving a resume or a cached file costs: file identities (one stat per image), the sha256 of a model's
weights, of a hub blob, and of a descriptor store's rows, at the sizes users meet.

    python benchmarks/provenance.py --files 100000 --params 1.26e9 --blob-gb 5.03 --store-rows 18871
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import report

from unipr3d_jax.provenance import content_digest, files_digest, weights_fingerprint
from unipr3d_jax.retrieval.store import DescriptorStore, prefix_digest

DESCRIPTOR_DIM = 17152


def _timed(work, repeats: int = 2) -> float:
    """The fastest of `repeats` runs (the first also warms the page cache)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        best = min(best, time.perf_counter() - start)
    return best


def _weights_seconds(params: int, chunk: int = 25_000_000) -> float:
    """The fingerprint of a variables tree of `params` float32 values in arrays of `chunk` (freed on return)."""
    leaves = {f"w{i}": np.full(min(chunk, params - i * chunk), 0.5, np.float32) for i in range(-(-params // chunk))}
    return _timed(lambda: weights_fingerprint({"params": leaves}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--files", type=int, default=100_000, help="image files stat-ed (times scaled to a million)")
    parser.add_argument("--params", type=float, default=1.26e9, help="float32 parameters (VGGT-1B plus the heads)")
    parser.add_argument("--blob-gb", type=float, default=5.03, help="hub blob size (VGGT-1B's model.safetensors)")
    parser.add_argument("--store-rows", type=int, default=18_871, help="database rows (MSLS val's database)")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(dir=Path.cwd()) as scratch:
        scratch = Path(scratch)
        images = scratch / "images"
        images.mkdir()
        for i in range(args.files):
            (images / f"{i:07d}.jpg").write_bytes(b"x")
        items = [[f"{i:07d}.jpg"] for i in range(args.files)]
        seconds = _timed(lambda: files_digest(items, images))
        rows.append({"what": "image files' size and mtime (files_digest)", "size": f"{args.files:,} files",
                     "seconds": seconds, "per_million_images_s": seconds * 1e6 / args.files})

        rows.append({"what": "model weights (weights_fingerprint)", "size": f"{args.params / 1e9:.2f} G float32",
                     "seconds": _weights_seconds(int(args.params))})

        blob = scratch / "blob"
        block = np.random.default_rng(0).bytes(1 << 26)
        with open(blob, "wb") as f:
            left = int(args.blob_gb * 1e9)
            while left:
                left -= f.write(block[:min(left, len(block))])
        size_gb = blob.stat().st_size / 1e9
        seconds = _timed(lambda: content_digest(blob, hashlib.sha256()))
        rows.append({"what": "hub blob (sha256 of the file)", "size": f"{size_gb:.2f} GB", "seconds": seconds})
        blob.unlink()

        store = DescriptorStore(scratch / "database.npy", args.store_rows, DESCRIPTOR_DIM)
        for start in range(0, args.store_rows, 1024):
            store.append(np.full((min(1024, args.store_rows - start), DESCRIPTOR_DIM), 0.25, np.float32))
        store.close()
        seconds = _timed(lambda: prefix_digest(scratch / "database.npy", args.store_rows))
        rows.append({"what": "descriptor store's rows (resume proof)",
                     "size": f"{args.store_rows:,} x {DESCRIPTOR_DIM:,} float32", "seconds": seconds})
    report("provenance", rows, ["what", "size", "seconds", "per_million_images_s"])


if __name__ == "__main__":
    main()
