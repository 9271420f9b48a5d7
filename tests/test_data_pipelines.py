"""Grain pipelines: process shards, GSV-Cities place batches, MSLS training tuples, exact resumption."""

import dataclasses
import multiprocessing
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import grain
import numpy as np
import pytest

from fakes.datasets import msls_rows, write_jpeg, write_msls_folder
from unipr3d_jax.data import DatasetError
from unipr3d_jax.data.decode import load_rgb
from unipr3d_jax.data.msls import msls_training_set
from unipr3d_jax.data.pipelines import (InputStalled, gsv_batches, mine_hard_negatives, msls_tuples, shard_for_process,
                                        to_iterator)

SIZE = (28, 42)


@pytest.fixture(scope="module")
def image_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("images")
    for i in range(12):
        write_jpeg(root / f"img{i:02d}.jpg", i)
    return root


def _take(iterator, n):
    return [next(iterator) for _ in range(n)]


def test_sharding_splits_without_overlap(image_root):
    dataset = grain.MapDataset.range(7)
    shards = [list(shard_for_process(dataset, i, 3)) for i in range(3)]
    assert shards == [[0, 3, 6], [1, 4], [2, 5]]


@pytest.fixture(scope="module")
def gsv(image_root):
    return {10: [f"img{i:02d}.jpg" for i in range(0, 4)], 20: [f"img{i:02d}.jpg" for i in range(4, 10)],
            30: [f"img{i:02d}.jpg" for i in range(8, 12)], 40: [f"img{i:02d}.jpg" for i in range(0, 12, 2)]}


def test_gsv_batches(image_root, gsv):
    epoch = list(gsv_batches(gsv, image_root, SIZE, places_per_batch=2, seed=3, augment=False))
    assert len(epoch) == 2 and epoch[0]["images"].shape == (2, 4, 1, *SIZE, 3)
    labels = np.concatenate([b["labels"] for b in epoch])
    assert sorted(labels[:, 0].tolist()) == [10, 20, 30, 40] and (labels == labels[:, :1]).all()
    for batch in epoch:
        for row, place in enumerate(batch["labels"][:, 0]):
            images = {p: load_rgb(image_root / p, SIZE) for p in gsv[int(place)]}
            drawn = [next(p for p, im in images.items() if np.array_equal(im, batch["images"][row, k, 0]))
                     for k in range(4)]
            assert len(set(drawn)) == 4  # without replacement, all from this place
    again = list(gsv_batches(gsv, image_root, SIZE, places_per_batch=2, seed=3, augment=False))
    np.testing.assert_array_equal(again[1]["images"], epoch[1]["images"])
    other = np.concatenate([b["labels"][:, 0] for b in gsv_batches(gsv, image_root, SIZE, 2, seed=4)])
    assert other.tolist() != labels[:, 0].tolist()
    with pytest.raises(ValueError, match="fewer than 5 images"):
        gsv_batches(gsv, image_root, SIZE, 2, images_per_place=5)


def test_training_augmentation_is_drawn_per_image_and_reproducible(image_root, gsv):
    plain = list(gsv_batches(gsv, image_root, SIZE, places_per_batch=2, seed=3, augment=False))[0]["images"]
    augmented = [list(gsv_batches(gsv, image_root, SIZE, places_per_batch=2, seed=3))[0]["images"] for _ in range(2)]
    np.testing.assert_array_equal(augmented[0], augmented[1])
    changed = [not np.array_equal(a, p) for a, p in zip(augmented[0].reshape(8, -1), plain.reshape(8, -1))]
    assert sum(changed) >= 6


@pytest.mark.parametrize("workers", [0, 2])
def test_resumed_iterator_sees_the_same_batches(image_root, gsv, workers):
    dataset = gsv_batches(gsv, image_root, SIZE, places_per_batch=1, seed=5).repeat(3)
    iterator = to_iterator(dataset, workers=workers)
    _take(iterator, 3)
    state = iterator.get_state()
    expected = _take(iterator, 4)
    resumed = to_iterator(dataset, workers=workers)
    resumed.set_state(state)
    for a, b in zip(_take(resumed, 4), expected):
        np.testing.assert_array_equal(a["images"], b["images"])
        np.testing.assert_array_equal(a["labels"], b["labels"])


def test_the_input_pipeline_imports_neither_flax_nor_the_model():
    """Each worker process imports the pipeline to read its transforms: without the model (0.5 s) and SciPy's
    KD-tree (0.4 s) it starts about 0.9 s sooner here."""
    loaded = subprocess.run([sys.executable, "-c", "import sys, unipr3d_jax.data.pipelines; "
                             "print(sorted(m for m in sys.modules if m.split('.')[0] in ('flax', 'optax') or m in "
                             "('unipr3d_jax.backbone', 'unipr3d_jax.model', 'unipr3d_jax.weights', 'scipy.spatial')))"],
                            capture_output=True, text=True, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert loaded.returncode == 0 and loaded.stdout.strip() == "[]", loaded.stdout[-2000:] + loaded.stderr[-2000:]


@dataclasses.dataclass(frozen=True)
class _CountReads:
    """Appends a byte to `path` for every element read, in whichever thread or worker process reads it."""

    path: Path

    def __call__(self, element):
        with open(self.path, "ab") as marks:
            marks.write(b".")
        return element


@pytest.mark.parametrize("workers", [0, pytest.param(2, marks=pytest.mark.slow)])
def test_while_the_consumer_waits_no_more_than_the_read_ahead_is_read_at_392x518(image_root, gsv, workers, tmp_path):
    """Counts the batches read, not the bytes resident: those also hold what the allocator keeps and what a worker
    loads on its first batches (up to six batches' worth in one worker here on a busy hour), and a bound on them
    missed 16 batches of read-ahead where 2 were asked for. grain's own read-ahead (500 by 16 threads) reads all 60."""
    size, read_ahead, reads = (392, 518), 2, tmp_path / "reads"
    batches = gsv_batches(gsv, image_root, size, places_per_batch=4, seed=1, augment=False).repeat(60)
    iterator = to_iterator(batches.map(_CountReads(reads)), workers=workers, read_ahead=read_ahead)
    first = next(iterator)["images"]
    assert first.dtype == np.uint8 and first.shape == (4, 4, 1, *size, 3)  # 9.7 MB a batch; float32 would be 39
    time.sleep(6)  # the consumer stops: the readers fill their read-ahead and wait
    # Read beyond the batch taken: the read-ahead; with workers, in each worker's lane (4 more: see to_iterator).
    held = read_ahead if workers == 0 else workers * (read_ahead + 4)  # 2 or 12 batches of 9.7 MB
    assert 1 < reads.stat().st_size <= 1 + held
    assert next(iterator)["images"].shape == first.shape
    iterator.close()


_RELEASE = threading.Event()  # set by the test; in a worker process it stays unset and the read never returns


def _stuck_at_three(i):
    if i == 3:
        _RELEASE.wait()
    return {"i": np.int64(i)}


@pytest.mark.parametrize("workers", [0, pytest.param(2, marks=pytest.mark.slow)])
def test_a_read_that_never_returns_is_an_error_naming_the_setting_and_the_workers(workers):
    others = {c.pid for c in multiprocessing.active_children()}
    iterator = to_iterator(grain.MapDataset.range(60).map(_stuck_at_three), workers=workers, stall_timeout=60,
                           setting="config.data.stall_timeout")
    assert [int(next(iterator)["i"]) for _ in range(3)] == [0, 1, 2]  # the workers' start-up takes seconds here
    iterator.timeout = 2
    state = "2 of its 2 worker processes alive" if workers else "read in this process by grain's threads"
    try:
        with pytest.raises(InputStalled, match=rf"no batch came from the input pipeline in 2 s "
                                               rf"\(config.data.stall_timeout\); it is {state}"):
            next(iterator)
    finally:
        _RELEASE.set()
        for worker in (c for c in multiprocessing.active_children() if c.pid not in others):
            worker.kill()  # stuck in the read for good; it would outlive the test run
            worker.join()
    assert iterator.get_state() is not None  # still the grain iterator underneath


@pytest.fixture(scope="module")
def msls_train(tmp_path_factory):
    root = tmp_path_factory.mktemp("msls_train")
    db = [(f"S{k}", list(range(5)), [(100.0 * k + 2 * i, 0.0) for i in range(5)]) for k in range(12)]
    queries = [(f"Q{k}", list(range(5)), [(100.0 * k + 2 * i + 3, 0.0) for i in range(5)]) for k in (0, 3, 6, 9)]
    queries.append(("far", list(range(5)), [(5000.0 + i, 0.0) for i in range(5)]))
    write_msls_folder(root / "train_val/trondheim/database", msls_rows(db), seed=11)
    write_msls_folder(root / "train_val/trondheim/query", msls_rows(queries), seed=12)
    return msls_training_set(root, ("trondheim",))


def test_msls_training_set(msls_train):
    places = msls_train.places
    assert len(places.database) == 12 and len(places.queries) == 4  # the far query has no positive
    assert [p.tolist() for p in places.positives] == [[0], [3], [6], [9]]
    assert [n.tolist() for n in msls_train.non_negatives] == [[0], [3], [6], [9]]


def test_msls_tuples(msls_train):
    dataset = msls_tuples(msls_train, SIZE, num_positives=2, num_negatives=8, queries_per_epoch=3, seed=1,
                          augment=False)
    tuples = list(dataset)
    assert len(tuples) == 3 and tuples[0]["images"].shape == (11, 5, *SIZE, 3)
    places = msls_train.places
    for t in tuples:
        q = int(t["query"])
        assert set(t["positives"].tolist()) <= set(places.positives[q].tolist())
        assert not set(t["negatives"].tolist()) & set(msls_train.non_negatives[q].tolist())
        assert len(set(t["negatives"].tolist())) == 8
        anchors = [places.queries[q][0]] + [places.database[j][0] for j in (*t["positives"], *t["negatives"])]
        for row, anchor in enumerate(anchors):  # the anchor (centre) frame stays first
            np.testing.assert_array_equal(t["images"][row, 0], load_rgb(places.root / anchor, SIZE))
    assert len({int(t["query"]) for t in tuples}) == 3
    def epoch_queries(epoch):
        return [int(t["query"]) for t in msls_tuples(msls_train, SIZE, 2, 8, queries_per_epoch=3, epoch=epoch, seed=1)]

    assert epoch_queries(0) == [int(t["query"]) for t in tuples]
    assert epoch_queries(1) != epoch_queries(0)
    with pytest.raises(DatasetError, match="fewer than 12 database sequences"):
        msls_tuples(msls_train, SIZE, num_negatives=12)


def test_mined_negatives(msls_train):
    places = msls_train.places
    rng = np.random.default_rng(0)
    database = rng.normal(size=(len(places.database), 6))
    queries = database[[0, 3, 6, 9]] + 0.01  # each query looks like its own positive
    candidates = np.arange(12)
    mined = mine_hard_negatives(msls_train, queries, candidates, database, num_negatives=3)
    for q, row in enumerate(mined):
        distances = ((database - queries[q]) ** 2).sum(-1)
        expected = [j for j in np.argsort(distances) if j not in msls_train.non_negatives[q]][:3]
        assert row.tolist() == expected and places.positives[q][0] not in row
    tuples = list(msls_tuples(msls_train, SIZE, num_negatives=3, mined_negatives=mined))
    assert all(t["negatives"].tolist() == mined[int(t["query"])].tolist() for t in tuples)


def test_bad_training_images_raise_or_are_skipped_and_counted(tmp_path, gsv, image_root, caplog):
    import shutil

    for name in {p for paths in gsv.values() for p in paths}:
        shutil.copy(image_root / name, tmp_path / name)
    (tmp_path / "img11.jpg").write_bytes((image_root / "img11.jpg").read_bytes()[:200])  # only place 30 has it
    with pytest.raises(DatasetError, match="img11.jpg: truncated JPEG"):
        list(gsv_batches(gsv, tmp_path, SIZE, places_per_batch=1, seed=0))
    with caplog.at_level("WARNING"):
        batches = list(to_iterator(gsv_batches(gsv, tmp_path, SIZE, places_per_batch=1, seed=0,
                                               on_bad_image="skip")))
    assert sorted(int(b["labels"][0, 0]) for b in batches) == [10, 20, 40]
    [skipped] = [r.getMessage() for r in caplog.records if "skipped a training sample" in r.getMessage()]
    assert "img11.jpg: truncated JPEG" in skipped and "so far in this process" in skipped
    with pytest.raises(ValueError, match="on_bad_image must be one of"):
        gsv_batches(gsv, tmp_path, SIZE, 1, on_bad_image="substitute")
