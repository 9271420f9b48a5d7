"""Backbone features for image files.

    python -m unipr3d_jax.extract --checkpoint CKPT --image-size 392x518 --out features.npz frame0.png frame1.png ...

The images form one sequence (first file = anchor frame) unless --separate is given, in which case each image is its
own single-frame sequence. The .npz holds dino_cls, dino_registers, dino_patches and the requested `layers`.
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from unipr3d_jax.cli import add_attention, add_image_size, location_argument
from unipr3d_jax.data.decode import load_image
from unipr3d_jax.images import check_image_range
from unipr3d_jax.locations import atomic_write
from unipr3d_jax.weights import load_backbone


def parse_layers(text: str):
    if text in ("all", "last"):
        return "all" if text == "all" else None
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"--layers must be 'last', 'all' or indices like 0,-1; got {text!r}") from error


def extract_features(model, variables, images: np.ndarray, return_layers=None) -> dict[str, np.ndarray]:
    """images: float32 (B, S, H, W, 3) in [0, 1]; returns host arrays."""
    check_image_range(images)
    out = jax.jit(lambda v, x: model.apply(v, x, return_layers=return_layers))(variables, images)
    return {k: np.asarray(v) for k, v in jax.device_get(out).items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m unipr3d_jax.extract", description=__doc__.split("\n")[0])
    parser.add_argument("images", nargs="+", type=location_argument,
                        help="image files (frames of one sequence, in order)")
    parser.add_argument("--checkpoint", required=True, help="VGGT checkpoint file or converted directory")
    add_image_size(parser, (392, 518))
    add_attention(parser)
    parser.add_argument("--layers", type=parse_layers, default=None, help="'last' (default), 'all' or 0,-1,...")
    parser.add_argument("--separate", action="store_true", help="treat every image as its own sequence")
    parser.add_argument("--out", type=location_argument, required=True, help="output .npz")
    args = parser.parse_args(argv)
    try:
        frames = np.stack([load_image(p, args.image_size) for p in args.images])
        images = frames[:, None] if args.separate else frames[None]
        model, variables = load_backbone(args.checkpoint, attention_implementation=args.attention)
        features = extract_features(model, variables, images, args.layers)
        atomic_write(args.out, lambda f: np.savez(f, **features))
    except (ValueError, OSError) as error:  # unreadable images or weights, bad sizes, a refused write
        print(f"error: {error}", file=sys.stderr)
        return 1
    for name, value in features.items():
        print(f"{name:16s} {np.shape(value)!s:28s}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
