"""What the heads look at: per-patch assignment mass of the 3D (geo) and 2D (dino) optimal-transport heads.

A patch token's mass outside the dustbin is how much it contributes to the descriptor's cluster part (the paper's
Fig. 4 shows these maps over the image); a dustbin-bound patch contributes nothing.
"""

from __future__ import annotations

import numpy as np

HEAD_NAMES = {"3d": "geo_salad_head", "2d": "dino_salad_head"}


def patch_assignment_maps(model, variables, images, frame_mask=None) -> dict[str, np.ndarray]:
    """{"3d": (B, S, h, w), "2d": (B, S, h, w)}: each patch's total assignment to the clusters (1 minus its dustbin
    share), on the patch grid h = H // patch, w = W // patch."""
    images = np.asarray(images)
    if images.ndim != 5:
        raise ValueError(f"images must be (batch, frames, height, width, 3), got shape {images.shape}")
    batch, frames, height, width = images.shape[:4]
    patch = model.config.backbone.patch_size
    grid = (height // patch, width // patch)
    _, state = model.apply(variables, images, frame_mask, mutable=["intermediates"])
    maps = {}
    for label, head in HEAD_NAMES.items():
        (assignment,) = state["intermediates"][head]["patch_assignment"]  # (B, clusters, S * P)
        maps[label] = np.asarray(assignment.sum(axis=1)).reshape(batch, frames, *grid)
    return maps
