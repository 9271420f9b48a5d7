"""Descriptors of every window of L consecutive frames of one ordered sequence (a video, a folder of frames).

With stride 1 each frame belongs to L windows. DINOv2 sees one frame at a time, so its output is computed once per
frame and reused by every window containing it; only the alternating frame/global blocks and the heads run per
window. At L = 5 that leaves out 4 of every 5 DINOv2 passes (about a fifth of the sequence FLOPs of VGGT-1B).
Windows are anchor-first (centre frame, then the others in time order), as in the evaluation sets.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from unipr3d_jax.backbone import encode_frames
from unipr3d_jax.data.sequences import anchor_first


def window_frames(num_frames: int, length: int) -> np.ndarray:
    """(num_frames - length + 1, length) frame indices of every window, anchor first."""
    if num_frames < length:
        raise ValueError(f"{num_frames} frames cannot make a window of {length}")
    return np.array([anchor_first(list(range(start, start + length))) for start in range(num_frames - length + 1)])


def sliding_window_descriptors(model, variables, load_frames: Callable[[np.ndarray], np.ndarray], num_frames: int,
                               length: int, batch_size: int = 8) -> np.ndarray:
    """(num_frames - length + 1, D) descriptors of the windows of `window_frames`, each frame through DINOv2 once.

    `load_frames(indices)` returns those frames as float32 (n, H, W, 3) in [0, 1]. Windows are described
    `batch_size` at a time from a block of the `length - 1 + batch_size` frames they span: the last `length - 1`
    of the previous block and `batch_size` newly loaded and encoded ones. Every call has one fixed shape (indices
    past the end repeat the last frame, whose results are dropped), so each step compiles once.
    """
    if batch_size < length - 1:
        raise ValueError(f"batch_size must be at least length - 1 = {length - 1}, got {batch_size}")
    windows = window_frames(num_frames, length)
    encode, describe = _compiled(model)

    def encoded(first: int):  # frames first, ..., first + batch_size - 1
        images = load_frames(np.minimum(np.arange(first, first + batch_size), num_frames - 1))
        return images, encode(variables, images)

    images, tokens = encoded(0)
    tail_images, tail_tokens = images[:length - 1], jax.tree.map(lambda t: t[:length - 1], tokens)
    out = []
    for start in range(0, len(windows), batch_size):
        new_images, new_tokens = encoded(start + length - 1)
        block_images = jnp.concatenate([tail_images, new_images])  # frames start, ..., start + length - 2 + batch
        block_tokens = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), tail_tokens, new_tokens)
        rows = windows[start:start + batch_size] - start
        padded = np.concatenate([rows, np.repeat(rows[:1], batch_size - len(rows), axis=0)])
        out.append(np.asarray(describe(variables, block_images, block_tokens, padded))[:len(rows)])
        tail_images = block_images[batch_size:]
        tail_tokens = jax.tree.map(lambda t: t[batch_size:], block_tokens)
    return np.concatenate(out)


@functools.lru_cache(maxsize=4)
def _compiled(model):
    """(encode, describe) jitted once per model. describe(variables, frames, tokens, rows) gathers the windows'
    frames and DINOv2 outputs by the (batch, length) row indices and runs the rest of the model on them."""
    config = model.config.backbone

    def describe(variables, frames, tokens, rows):
        dino = {k: v[rows] for k, v in tokens.items()}
        return model.apply(variables, frames[rows], dino=dino)

    return jax.jit(lambda v, x: encode_frames(config, v, x)), jax.jit(describe)
