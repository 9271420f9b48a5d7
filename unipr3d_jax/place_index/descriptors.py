"""The identity of the model that made a place index, and its descriptors of a build's or a query's items."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from unipr3d_jax.data.pipelines import LoadFrames
from unipr3d_jax.pass_progress import PassProgress
from unipr3d_jax.retrieval.projection import Projection
from unipr3d_jax.retrieval.sharded import DatabaseShard

STALL_SETTING = "--stall-timeout"


def model_identity(model, variables) -> str:
    """A fingerprint of the model's sizes and of its heads' weights (which every checkpoint trains): descriptors
    of different models are not comparable. How it computes (dtype, attention kernel, remat, parameter layout) is
    not part of it."""
    import jax

    sizes = model.config.backbone.replace(compute_dtype="float32", attention_implementation=None, remat="none",
                                          scan_layers=False)
    digest = hashlib.sha256(model.config.heads.__repr__().encode() + sizes.__repr__().encode())
    for head in ("geo_salad_head", "dino_salad_head"):
        for leaf in jax.tree.leaves(variables["params"][head]):
            digest.update(np.asarray(leaf, np.float32).tobytes())
    return digest.hexdigest()[:16]


def describe(model, variables, items: list[list[str]], size_hw, batch_size: int,
             progress: PassProgress | None = None, projection: Projection | None = None,
             split: bool = False, stall_timeout: float = 0) -> tuple[np.ndarray | DatabaseShard, dict]:
    """(descriptors, the pass's stats) of the items `frames.make_items` made, on every device, projected with
    `projection`; the frames that overlapping windows share go through DINOv2 once (unipr3d_jax.inference). With
    `progress`, into its store, continuing what an interrupted build of the same items left there; with `split`
    too, each process keeps its own rows in its own part of that store (a `DatabaseShard`). A batch of images
    that takes over `stall_timeout` seconds (> 0) to read raises InputStalled."""
    from unipr3d_jax.inference import Describer

    describer = Describer(model, variables, batch_size=batch_size, projection=projection,
                          stall_timeout=stall_timeout, stall_setting=STALL_SETTING)
    descriptors = describer(items, LoadFrames(Path(), tuple(size_hw)), desc="describing",
                            store_path=None if progress is None else progress.store, progress=progress,
                            split_store=split)
    return descriptors, describer.stats
