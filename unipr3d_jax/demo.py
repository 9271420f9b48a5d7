"""The quick-start job: convert a VGGT checkpoint, render a short street sequence, extract backbone features.

The training and evaluation demo replaces this once those parts exist; for now it exercises the converter, image
loading and the backbone end to end on CPU in seconds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from unipr3d_jax.convert import main as convert_main
from unipr3d_jax.extract import main as extract_main


def street_frames(count: int, height: int, width: int, seed: int = 0) -> np.ndarray:
    """A camera moving along a street of coloured facades: uint8 RGB frames (count, height, width, 3)."""
    rng = np.random.default_rng(seed)
    facade_width = 40
    colours = rng.integers(40, 230, size=(64, 3))
    rows = np.arange(height)[:, None]
    horizon = height // 2
    frames = []
    for step in range(count):
        cols = np.arange(width)[None, :] + step * 12  # the camera moves 12 pixels a frame
        facade = colours[(cols // facade_width) % len(colours)]
        windows = ((cols % facade_width) // 10 % 2 == 1) & (rows % 24 < 12) & (rows < horizon)
        image = np.where((rows < horizon)[..., None], facade, 90)  # facades above, grey road below
        image = np.where(windows[..., None], 30, image)
        image = np.where((rows < height // 6)[..., None], np.array([135, 180, 235]), image)  # sky
        frames.append(np.broadcast_to(image, (height, width, 3)).astype(np.uint8))
    return np.stack(frames)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m unipr3d_jax.demo", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="upstream VGGT checkpoint (.safetensors or .pt)")
    parser.add_argument("--workdir", type=Path, default=Path("runs/demo"))
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--size", default="392x518")
    args = parser.parse_args(argv)
    import cv2

    args.workdir.mkdir(parents=True, exist_ok=True)
    converted = args.workdir / "backbone"
    if not converted.exists():
        print(f"[1/3] converting {args.checkpoint} -> {converted}")
        if convert_main([args.checkpoint, str(converted)]):
            return 1
    height, width = (int(v) for v in args.size.split("x"))
    paths = []
    for i, frame in enumerate(street_frames(args.frames, height, width)):
        paths.append(args.workdir / f"street_{i:02d}.png")
        cv2.imwrite(str(paths[-1]), frame[..., ::-1])
    print(f"[2/3] rendered {len(paths)} street frames of {height}x{width} in {args.workdir}")
    print("[3/3] extracting backbone features for the sequence")
    return extract_main([*map(str, paths), "--checkpoint", str(converted), "--size", args.size, "--layers", "all",
                         "--out", str(args.workdir / "features.npz")])


if __name__ == "__main__":
    sys.exit(main())
