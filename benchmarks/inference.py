"""The inference engine (unipr3d_jax.inference): descriptor throughput against the number of devices, and the
frame cache on MSLS-style sequences of 5 against describing every window from its frames.

    python benchmarks/inference.py --preset tiny --image-size 112x140 --devices 1 2 4 8

On CPU the devices are simulated (`--xla_force_host_platform_device_count=8`, set here): they share the machine's
cores, so this checks that the work is split (rows per device, one compilation per pass), not that it scales;
real scaling needs several accelerators. The second table renders a small MSLS world (val cities, one traversal per
side) and runs the msls_val_seq passes at L = 5 both ways.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from common import report  # noqa: E402

from unipr3d_jax import HeadConfig, UniPR3DConfig, init_unipr3d, preset  # noqa: E402
from unipr3d_jax.cli import image_size
from unipr3d_jax.config import PRESETS  # noqa: E402
from unipr3d_jax.data.pipelines import LoadFrames  # noqa: E402
from unipr3d_jax.data.registry import load_dataset  # noqa: E402
from unipr3d_jax.data.synthetic import write_msls  # noqa: E402
from unipr3d_jax.evaluation import score  # noqa: E402
from unipr3d_jax.inference import Describer  # noqa: E402
from unipr3d_jax.sharding import make_mesh  # noqa: E402


def _timed(describer: Describer, items, load, **options):
    start = time.perf_counter()
    out = describer(items, load, **options)
    return out, time.perf_counter() - start


def device_scaling(model, variables, size_hw, device_counts, batch: int, images: int) -> list[dict]:
    rng = np.random.default_rng(0)
    frames = {f"{i}": rng.uniform(size=size_hw + (3,)).astype(np.float32) for i in range(images)}
    items = [(k,) for k in frames]

    def load(keys):
        return np.stack([frames[k] for k in keys])

    rows = []
    for count in device_counts:
        describer = Describer(model, variables, make_mesh(1, jax.devices()[:count]), batch)
        _, first = _timed(describer, items, load)
        out, steady = _timed(describer, items, load)
        compiles = sum(p._cache_size() for p in describer.programs.values())
        rows.append({"devices": count, "global_batch": describer.batch_size,
                     "per_device_batch": describer.batch_size // count, "images": len(items), "compiles": compiles,
                     "first_pass_s": first, "steady_pass_s": steady, "images_per_s": len(items) / steady,
                     "checksum": float(np.abs(out).sum())})
    return rows


def frame_reuse(model, variables, size_hw, frames: int, batch: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        write_msls(Path(tmp) / "msls", cities=("cph", "sf"), frames=frames, spacing=6.0, sequence_length=frames,
                   size_hw=size_hw)
        places = load_dataset("msls_val_seq", tmp, 5)
        load = LoadFrames(places.root, size_hw)
        describer = Describer(model, variables, batch_size=batch)
        for reuse in (True, False):
            describer(places.queries[:batch], load, reuse_frames=reuse)  # compile outside the timing
            database, db_s = _timed(describer, places.database, load, reuse_frames=reuse)
            db_frames = describer.stats["dino_frames"]
            queries, q_s = _timed(describer, places.queries, load, reuse_frames=reuse)
            recall = score(places, database, queries, ks=(1, 5))["metrics"]
            rows.append({"frame_cache": reuse, "windows": len(places.database) + len(places.queries),
                         "frames_in_windows": 5 * (len(places.database) + len(places.queries)),
                         "dino_passes": db_frames + describer.stats["dino_frames"], "seconds": db_s + q_s,
                         "R@1": recall["R@1"], "R@5": recall["R@5"]})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    parser.add_argument("--image-size", default="112x140", help="HxW, multiples of 14")
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--batch-size", type=int, default=8, help="global batch (rounded up to the devices)")
    parser.add_argument("--images", type=int, default=64, help="single images per scaling pass")
    parser.add_argument("--frames", type=int, default=40, help="frames per traversal of the MSLS world")
    args = parser.parse_args()
    size_hw = image_size(args.image_size)
    model, variables = init_unipr3d(UniPR3DConfig(preset(args.preset), HeadConfig()), jax.random.key(0))
    settings = f"{args.preset}_{args.image_size}"
    scaling = device_scaling(model, variables, size_hw, [n for n in args.devices if n <= jax.device_count()],
                             args.batch_size, args.images)
    report(f"inference_devices_{settings}", scaling, list(scaling[0]))
    reuse = frame_reuse(model, variables, size_hw, args.frames, args.batch_size)
    report(f"inference_frame_cache_{settings}", reuse, list(reuse[0]))


if __name__ == "__main__":
    main()
