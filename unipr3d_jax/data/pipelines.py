"""Grain pipelines: GSV-Cities place batches and MSLS training tuples, and loading frames for every pipeline.

Every pipeline is a `grain.MapDataset` (random access, deterministic given its seed), so a run can shard it by JAX
process, decode with several worker processes (`to_iterator(..., workers=N)`), and checkpoint and restore its
iterator with grain's own `get_state()` / `set_state()`: a resumed run sees exactly the batches it would have seen.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import queue
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import grain
import jax
import numpy as np

from unipr3d_jax.data.augment import rand_augment
from unipr3d_jax.data.decode import load_rgb
from unipr3d_jax.data.image_records import RecordImages
from unipr3d_jax.data.msls import SequenceTrainingSet
from unipr3d_jax.data.records import DatasetError
from unipr3d_jax.locations import under


# grain reads 500 elements ahead by default, an element being a whole batch here: tens of GB at 392x518.
DEFAULT_READ_AHEAD = 4


def read_options(read_ahead: int) -> grain.ReadOptions:
    """At most `read_ahead` elements read ahead of the consumer, by as many threads."""
    if isinstance(read_ahead, bool) or not isinstance(read_ahead, int) or read_ahead < 1:
        raise ValueError(f"read_ahead must be a whole number of elements >= 1, got {read_ahead!r}")
    return grain.ReadOptions(num_threads=read_ahead, prefetch_buffer_size=read_ahead)


@dataclasses.dataclass(frozen=True)
class LoadFrames:
    """One item (a tuple of image paths relative to `root`: a folder, or a TFDS build's records) to uint8
    (S, H, W, 3) (the model divides by 255 on the devices); with `augment`, RandAugment (3 operations) is drawn
    independently for every frame from `rng`, after resizing as the reference does."""

    root: Path | RecordImages
    size_hw: tuple[int, int]
    augment: bool = False

    def __call__(self, paths: Sequence[str], rng: np.random.Generator | None = None) -> np.ndarray:
        if isinstance(self.root, RecordImages):
            frames = [self.root.load_rgb(p, self.size_hw) for p in paths]
        else:
            frames = [load_rgb(under(self.root, p), self.size_hw) for p in paths]
        if self.augment:
            frames = [rand_augment(f, rng) for f in frames]
        return np.stack(frames)


BAD_IMAGE_POLICIES = ("raise", "skip")
_log = logging.getLogger(__name__)
_skipped = 0


def skipping_bad_images(draw: Callable, policy: str) -> Callable:
    """`draw` as is ("raise"), or returning None for a sample whose image cannot be used ("skip"), after logging
    the file, the reason and this process's running count. Never substitutes an image."""
    if policy not in BAD_IMAGE_POLICIES:
        raise ValueError(f"on_bad_image must be one of {BAD_IMAGE_POLICIES}, got {policy!r}")
    if policy == "raise":
        return draw

    def guarded(*args):
        global _skipped
        try:
            return draw(*args)
        except DatasetError as error:
            _skipped += 1
            _log.warning("skipped a training sample (%d skipped so far in this process): %s", _skipped, error)
            return None

    return guarded


def pad_batch(elements: Sequence[dict], batch_size: int) -> dict:
    """Stacks elements and pads to `batch_size` with zeros; `valid` marks the real rows."""
    batch = {k: np.stack([e[k] for e in elements]) for k in elements[0]}
    missing = batch_size - len(elements)
    if missing:
        batch = {k: np.concatenate([v, np.zeros((missing,) + v.shape[1:], v.dtype)]) for k, v in batch.items()}
    batch["valid"] = np.arange(batch_size) < len(elements)
    return batch


def shard_for_process(dataset: grain.MapDataset, index: int | None = None, count: int | None = None):
    """Process `index` of `count` (default: this JAX process of all) gets every count-th element."""
    index = jax.process_index() if index is None else index
    count = jax.process_count() if count is None else count
    return dataset[index::count]


def gsv_batches(places: dict[int, list[str]], root, size_hw: tuple[int, int], places_per_batch: int,
                images_per_place: int = 4, seed: int = 0, augment: bool = True, on_bad_image: str = "raise",
                read_ahead: int = DEFAULT_READ_AHEAD):
    """One epoch of {"images": (P, K, 1, H, W, 3), "labels": (P, K)} from `root` (a folder or `RecordImages`):
    places shuffled, K images drawn per place without replacement (the reference's sampling), RandAugment per
    image, incomplete last batch dropped.

    A place with an unreadable image raises, or with on_bad_image="skip" is left out (logged and counted); the
    result is then an IterDataset, since batches no longer map to fixed positions, read `read_ahead` batches ahead."""
    short = [p for p, paths in places.items() if len(paths) < images_per_place]
    if short:
        raise ValueError(f"{len(short)} place(s) have fewer than {images_per_place} images, e.g. {short[:5]}")
    load = LoadFrames(root if isinstance(root, RecordImages) else Path(root), tuple(size_hw), augment)
    ids = sorted(places)

    def draw(place, rng: np.random.Generator):
        chosen = rng.choice(len(places[place]), images_per_place, replace=False)
        return {"images": np.stack([load([places[place][c]], rng) for c in sorted(chosen)]),
                "labels": np.full(images_per_place, place, np.int64)}

    dataset = grain.MapDataset.source(ids).shuffle(seed=seed).random_map(skipping_bad_images(draw, on_bad_image),
                                                                         seed=seed + 1)
    if on_bad_image == "skip":
        dataset = dataset.to_iter_dataset(read_options(read_ahead * places_per_batch)).filter(
            lambda sample: sample is not None)
    return dataset.batch(places_per_batch, drop_remainder=True)


def msls_tuples(train: SequenceTrainingSet, size_hw: tuple[int, int], num_positives: int = 2,
                num_negatives: int = 8, queries_per_epoch: int | None = None, epoch: int = 0, seed: int = 0,
                mined_negatives: np.ndarray | None = None, augment: bool = True, on_bad_image: str = "raise",
                read_ahead: int = DEFAULT_READ_AHEAD):
    """Training tuples {"images": (1 + nPos + nNeg, L, H, W, 3), "query", "positives", "negatives"} as the
    released multi-frame configuration draws them: positives from the query's positive sequences (with
    replacement only if there are too few), negatives uniformly from the database sequences outside its
    non-negatives; every sequence keeps its anchor frame first and shuffles the others, and every frame gets its
    own RandAugment draw. Each epoch takes a fresh
    random subset of `queries_per_epoch` queries (all if None), determined by (seed, epoch).

    `mined_negatives` (queries, nNeg), e.g. from `mine_hard_negatives`, replaces the random negatives.
    on_bad_image="skip" leaves out tuples with an unreadable image (logged and counted; an IterDataset results,
    read `read_ahead` tuples ahead)."""
    places, database = train.places, np.arange(len(train.places.database))
    allowed = [np.setdiff1d(database, non_negative) for non_negative in train.non_negatives]
    starved = [i for i, a in enumerate(allowed) if len(a) < num_negatives]
    if starved:
        raise DatasetError(f"{places.name}: {len(starved)} query sequence(s) have fewer than {num_negatives} "
                           f"database sequences outside their negative radius, e.g. {starved[:5]}")
    if mined_negatives is not None and np.shape(mined_negatives) != (len(places.queries), num_negatives):
        raise ValueError(f"mined_negatives must be (queries, num_negatives) = {(len(places.queries), num_negatives)}, "
                         f"got {np.shape(mined_negatives)}")
    load = LoadFrames(places.root, tuple(size_hw), augment)

    def draw(query: int, rng: np.random.Generator):
        positives = places.positives[query]
        chosen = rng.choice(positives, num_positives, replace=len(positives) < num_positives)
        negatives = (rng.choice(allowed[query], num_negatives, replace=False) if mined_negatives is None
                     else np.asarray(mined_negatives[query]))
        items = [places.queries[query]] + [places.database[j] for j in (*chosen, *negatives)]
        length = len(items[0])
        frames = [[item[0], *(item[1:][k] for k in rng.permutation(length - 1))] for item in items]
        return {"images": np.stack([load(f, rng) for f in frames]), "query": np.int64(query),
                "positives": chosen.astype(np.int64), "negatives": negatives.astype(np.int64)}

    queries = grain.MapDataset.range(len(places.queries)).shuffle(seed=seed + 7919 * epoch)
    if queries_per_epoch is not None:
        queries = queries[:queries_per_epoch]
    tuples = queries.random_map(skipping_bad_images(draw, on_bad_image), seed=seed + 7919 * epoch + 1)
    if on_bad_image == "skip":
        return tuples.to_iter_dataset(read_options(read_ahead)).filter(lambda t: t is not None)
    return tuples


def mine_hard_negatives(train: SequenceTrainingSet, query_descriptors: np.ndarray, candidates: np.ndarray,
                        candidate_descriptors: np.ndarray, num_negatives: int = 8) -> np.ndarray:
    """The offline variant's hook: for every query the `num_negatives` L2-nearest of a cached candidate pool of
    database sequences (whose descriptors the trainer has just refreshed), skipping its non-negatives."""
    candidates = np.asarray(candidates)
    distances = ((query_descriptors[:, None, :] - candidate_descriptors[None, :, :]) ** 2).sum(-1)
    mined = np.empty((len(query_descriptors), num_negatives), np.int64)
    for q, row in enumerate(distances):
        order = candidates[np.argsort(row, kind="stable")]
        usable = order[~np.isin(order, train.non_negatives[q])]
        if len(usable) < num_negatives:
            raise ValueError(f"query {q}: only {len(usable)} candidates lie outside its negative radius; "
                             f"enlarge the pool")
        mined[q] = usable[:num_negatives]
    return mined


class InputStalled(RuntimeError):
    """No batch came from the input pipeline for longer than its stall timeout."""


def to_iterator(dataset: grain.MapDataset | grain.IterDataset, workers: int = 0,
                read_ahead: int = DEFAULT_READ_AHEAD, stall_timeout: float = 0, setting: str = "config.stall_timeout"):
    """An iterator over the dataset with checkpointable state, decoding in `workers` processes if > 0. A map
    dataset's elements are read at most `read_ahead` ahead of the consumer, by as many threads, in each worker
    process with workers, whose lane to the consumer holds 4 more (grain's mp_prefetch with a buffer of 1: one the
    worker hands over, one in its queue, one buffered and one in hand in the consumer's thread for it). An iter
    dataset keeps the read-ahead it was made with. With `stall_timeout` > 0 seconds, waiting longer than that for
    one batch raises `InputStalled` naming `setting` and the workers' state, instead of waiting for ever."""
    if isinstance(dataset, grain.MapDataset):
        dataset = dataset.to_iter_dataset(read_options(read_ahead))
    if workers > 0:
        dataset = dataset.mp_prefetch(grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=1))
    if stall_timeout <= 0:
        return iter(dataset)
    others = {child.pid for child in multiprocessing.active_children()}  # this process's other children
    return _Watched(iter(dataset), stall_timeout, workers, setting, others)


class _Watched:
    """A grain iterator whose every next() is awaited for at most `timeout` seconds (on a daemon thread, so a
    stuck read cannot keep the process from exiting)."""

    def __init__(self, iterator, timeout: float, workers: int, setting: str, others: set[int]):
        self.iterator, self.timeout, self.workers, self.setting = iterator, timeout, workers, setting
        self.others = others

    def __iter__(self):
        return self

    def __next__(self):
        outcome: queue.SimpleQueue = queue.SimpleQueue()

        def fetch():
            try:
                outcome.put((True, next(self.iterator)))
            except BaseException as error:  # noqa: BLE001 - StopIteration and every failure go back to the caller
                outcome.put((False, error))

        threading.Thread(target=fetch, name="input-pipeline-next", daemon=True).start()
        try:
            ok, value = outcome.get(timeout=self.timeout)
        except queue.Empty:
            raise InputStalled(self._stalled_message()) from None
        if not ok:
            raise value
        return value

    def _stalled_message(self) -> str:
        if self.workers == 0:
            state = "read in this process by grain's threads (no worker processes)"
        else:
            alive = sorted(c.pid for c in multiprocessing.active_children() if c.pid not in self.others)
            state = (f"{len(alive)} of its {self.workers} worker processes alive"
                     + (f" (pids {', '.join(map(str, alive))})" if alive else ""))
        return (f"no batch came from the input pipeline in {self.timeout:g} s ({self.setting}); it is "
                f"{state}; a worker is stuck or too slow: raise {self.setting} (0: wait for ever) if its "
                "batches are just slow")

    def get_state(self):
        return self.iterator.get_state()

    def set_state(self, state) -> None:
        self.iterator.set_state(state)
