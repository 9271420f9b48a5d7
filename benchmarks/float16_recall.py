"""What storing database descriptors in float16 does to retrieval: recall and top-k agreement against float32.

Descriptors come from the tiny reference model (tests/fixtures/unipr3d_tiny.safetensors) on a generated street
world, the only model and images available offline; rerun with --checkpoint and a real set for real numbers.

    python benchmarks/float16_recall.py --database 300 --queries 60
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import report

from unipr3d_jax import load_unipr3d
from unipr3d_jax.cli import image_size
from unipr3d_jax.data.synthetic import write_vg
from unipr3d_jax.data.vg_format import vg_places
from unipr3d_jax.data.pipelines import LoadFrames
from unipr3d_jax.inference import Describer
from unipr3d_jax.retrieval import recall_at_k, search

REPO = Path(__file__).parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default=str(REPO / "tests/fixtures/unipr3d_tiny.safetensors"))
    parser.add_argument("--dino-num-heads", type=int, default=4)
    parser.add_argument("--database", type=int, default=300)
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--image-size", default="70x112")
    args = parser.parse_args()
    size = image_size(args.image_size)
    model, variables = load_unipr3d(args.checkpoint, dino_num_heads=args.dino_num_heads)
    with tempfile.TemporaryDirectory() as tmp:
        write_vg(Path(tmp), database=args.database, queries=args.queries, size_hw=size, workers=2)
        places = vg_places(tmp)
        describe, load = Describer(model, variables, batch_size=16), LoadFrames(places.root, size)
        database, queries = describe(places.database, load), describe(places.queries, load)
    rows, reference = [], None
    for dtype in ("float32", "float16"):
        _, neighbours = search(queries, database.astype(dtype), 10)
        reference = neighbours if reference is None else reference
        recalls = recall_at_k(neighbours, places.positives, (1, 5, 10))
        rows.append({"storage": dtype, "database": len(database), "queries": len(queries),
                     "descriptor_dim": database.shape[1], **{f"R@{k}": 100 * r for k, r in recalls.items()},
                     "top1_agreement": float(np.mean(neighbours[:, 0] == reference[:, 0])),
                     "top10_overlap": float(np.mean([len(set(a) & set(b)) / 10 for a, b in zip(neighbours, reference)]))})
    report("float16_recall", rows, list(rows[0]))


if __name__ == "__main__":
    main()
