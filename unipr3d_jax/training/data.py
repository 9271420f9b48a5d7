"""Training batches per epoch, as this process's share of each global micro-batch.

MSLS gives {"images": (b, 1 + nPos + nNeg, L, H, W, 3)} tuples; GSV-Cities gives {"images": (b, K, 1, H, W, 3),
"labels": (b, K)} place groups. Every epoch is a deterministic grain dataset of (seed, epoch), so the iterator's
position alone (saved in the checkpoint) lets a resumed run continue with exactly the batches it would have seen.
"""

from __future__ import annotations

import dataclasses

import grain
import jax
import numpy as np

from unipr3d_jax.data import gsv_cities, msls
from unipr3d_jax.data.image_records import RecordImages
from unipr3d_jax.data.pipelines import gsv_batches, msls_tuples, shard_for_process, to_iterator

KINDS = ("msls", "gsv_cities")
SOURCES = ("folder", "tfds")  # where the images come from: data.root, or a TFDS build in data.tfds_dir


def batch_shapes(config, global_batch: int) -> dict[str, jax.ShapeDtypeStruct]:
    """The arrays of one global micro-batch as the train step receives them (data.kind's layout above)."""
    height, width = config.image_size
    if config.kind == "msls":
        group, frames = 1 + config.num_positives + config.num_negatives, config.sequence_length
    else:
        group, frames = config.images_per_place, 1
    shapes = {"images": jax.ShapeDtypeStruct((global_batch, group, frames, height, width, 3), np.uint8)}
    if config.kind == "gsv_cities":  # int64 labels become JAX's int32
        shapes["labels"] = jax.ShapeDtypeStruct((global_batch, group), np.int32)
    return shapes


class NoTrainingBatch(ValueError):
    """An epoch gave no batch: every sample but a few was left out as unusable."""


class TrainingData:
    """The configured training set (read once) and its epochs."""

    def __init__(self, config, global_batch: int, seed: int):
        self.config, self.seed = config, seed
        processes = jax.process_count()
        if global_batch % processes:
            raise ValueError(f"batch_size={global_batch} must be divisible by the {processes} processes")
        self.local_batch = global_batch // processes
        size = tuple(config.image_size)
        # A TFDS build: its own copy of the tables, its records for the images.
        records = RecordImages(config.tfds_dir) if config.source == "tfds" else None
        tables, exists = (records.tables_root, records.has) if records else (config.root, None)
        if config.kind == "msls":
            cities = tuple(config.cities) or msls.TRAIN_CITIES
            self.train_set = msls.msls_training_set(tables, cities, config.sequence_length, config.positive_radius,
                                                    config.negative_radius, exists=exists)
            if records:
                places = dataclasses.replace(self.train_set.places, root=records)
                self.train_set = dataclasses.replace(self.train_set, places=places)
            available = len(self.train_set.places.queries)
            per_epoch = min(config.queries_per_epoch or available, available)
        elif config.kind == "gsv_cities":
            cities = tuple(config.cities) or gsv_cities.TRAIN_CITIES
            self.images = records or config.root
            self.places = gsv_cities.gsv_places(tables, cities, config.images_per_place, exists)
            per_epoch = len(self.places)
        else:
            raise ValueError(f"data.kind must be one of {KINDS}, got {config.kind!r}")
        self.size_hw = size
        self.samples_per_epoch = per_epoch
        self.steps_per_epoch = per_epoch // global_batch
        if self.steps_per_epoch < 1:
            raise ValueError(f"data: {per_epoch} training {'queries' if config.kind == 'msls' else 'places'} per "
                             f"epoch do not fill one batch of batch_size={global_batch}")

    def no_batch(self) -> NoTrainingBatch:
        """The error of an epoch that gave no batch (only data.on_bad_image='skip' drops samples)."""
        kind = "queries" if self.config.kind == "msls" else "places"
        left = self.samples_per_epoch - self.local_batch + 1
        return NoTrainingBatch(
            f"data: an epoch's {self.samples_per_epoch} training {kind} gave no batch of {self.local_batch}: "
            f"data.on_bad_image={self.config.on_bad_image!r} left out at least {left} of them as unusable (the "
            f"warnings above name their images); nothing is left to train on in "
            f"{self.config.root or self.config.tfds_dir}")

    def images_per_step(self, global_batch: int) -> int:
        c = self.config
        if c.kind == "msls":
            return global_batch * (1 + c.num_positives + c.num_negatives) * c.sequence_length
        return global_batch * c.images_per_place

    def epoch(self, epoch: int, mined_negatives: np.ndarray | None = None):
        """This process's micro-batches of one epoch, as a checkpointable iterator."""
        c = self.config
        if c.kind == "msls":
            tuples = msls_tuples(self.train_set, self.size_hw, c.num_positives, c.num_negatives,
                                 c.queries_per_epoch or None, epoch, self.seed, mined_negatives, c.augment,
                                 c.on_bad_image, read_ahead=c.read_ahead * self.local_batch)
            batches = self._batched(tuples.map(lambda t: {"images": t["images"]}))
        else:
            # gsv_batches batches itself; each process takes every process_count-th batch of local size.
            batches = gsv_batches(self.places, self.images, self.size_hw, self.local_batch, c.images_per_place,
                                  self.seed + epoch, c.augment, c.on_bad_image, c.read_ahead)
            batches = self._shard(batches)
        return to_iterator(batches, workers=c.workers, read_ahead=c.read_ahead, stall_timeout=c.stall_timeout,
                           setting="config.data.stall_timeout")

    def _batched(self, items):
        batches = items.batch(self.local_batch, drop_remainder=True)
        return self._shard(batches)

    @staticmethod
    def _shard(batches):
        if jax.process_count() == 1:
            return batches
        if not isinstance(batches, grain.MapDataset):
            raise ValueError("data.on_bad_image='skip' is not supported with several processes (their batch "
                             "counts would diverge); use 'raise'")
        return shard_for_process(batches)

