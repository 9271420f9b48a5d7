"""The inference engine on 8 simulated devices: the same descriptors as one device and as the model applied directly,
for single images, sequences and overlapping windows (each frame through DINOv2 once), one compilation per pass,
padding of batches the devices do not divide; and the sharded resident search against the streaming one."""

import jax
import numpy as np
import pytest
from numerics import assert_same_neighbours

from unipr3d_jax import inference, init_unipr3d, tiny_unipr3d
from unipr3d_jax.data.pipelines import LoadFrames
from unipr3d_jax.data.registry import load_dataset
from unipr3d_jax.data.sequences import anchor_first
from unipr3d_jax.data.synthetic import write_msls
from unipr3d_jax.evaluation import evaluate_places, score
from unipr3d_jax.inference import Describer, loaded_batches, plan_batches, plan_frame_cache
from unipr3d_jax.retrieval import recall_at_k, resident_search, search
from unipr3d_jax.place_index.frames import make_items
from unipr3d_jax.sharding import make_mesh

H, W = 42, 56


@pytest.fixture(scope="module")
def model_and_variables():
    return init_unipr3d(tiny_unipr3d(lora_rank=0), jax.random.key(0))


class Frames:
    """In-memory frames by key, counting what is loaded."""

    def __init__(self, count: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.frames = {f"f{i:02d}": rng.uniform(size=(H, W, 3)).astype(np.float32) for i in range(count)}
        self.loaded = []

    def __call__(self, keys):
        self.loaded.extend(keys)
        return np.stack([self.frames[k] for k in keys])


def _direct(model, variables, frames: Frames, items) -> np.ndarray:
    images = np.stack([np.stack([frames.frames[k] for k in i]) for i in items])
    return np.asarray(jax.jit(model.apply)(variables, images))


def _windows(traversals, length=5):
    """Anchor-first windows of stride 1 over consecutive traversals of frame keys, in traversal order."""
    return [tuple(anchor_first(list(t[s:s + length]))) for t in traversals for s in range(len(t) - length + 1)]


@pytest.mark.slow
def test_single_images_on_eight_devices_equal_one_device(model_and_variables):
    model, variables = model_and_variables
    frames = Frames(11)
    items = [(k,) for k in frames.frames]
    eight = Describer(model, variables, batch_size=3)  # rounded up to 8 rows, one per device; 11 = 8 + 3 padded
    one = Describer(model, variables, make_mesh(1, jax.devices()[:1]), batch_size=3)
    assert eight.batch_size == 8 and one.batch_size == 3
    ours = eight(items, frames)
    np.testing.assert_allclose(ours, one(items, frames), atol=1e-6, rtol=0)
    np.testing.assert_allclose(ours, _direct(model, variables, frames, items), atol=1e-6, rtol=0)
    assert eight.stats["batches"] == 2 and eight.stats["dino_frames"] == 11
    again = eight(items[:5], frames)  # another pass of another length: no new compilation
    np.testing.assert_array_equal(again, ours[:5])
    assert eight.programs["forward"]._cache_size() == 1


def test_a_model_with_adapters_describes_with_them_folded_into_its_kernels():
    """The Describer runs `model.inference_form`: no adapter matmuls, the descriptors of the model with them."""
    model, variables = init_unipr3d(tiny_unipr3d(lora_rank=4), jax.random.key(1))
    variables["lora"] = jax.tree.map(lambda x: x + 0.05, variables["lora"])  # lora_B starts at zero
    frames = Frames(3)
    items = [(k,) for k in frames.frames]
    describer = Describer(model, variables, make_mesh(1, jax.devices()[:1]), batch_size=3)
    assert "lora" not in describer.variables and describer.model.config.backbone.lora_rank == 0
    direct = _direct(model, variables, frames, items)
    assert np.abs(direct - _direct(model, {"params": variables["params"]}, frames, items)).max() > 1e-3
    np.testing.assert_allclose(describer(items, frames), direct, atol=1e-5, rtol=0)


def test_each_batch_is_dispatched_before_the_one_before_it_is_gathered(model_and_variables, monkeypatch):
    model, variables = model_and_variables
    frames = Frames(7)
    items = [(k,) for k in frames.frames]
    describer = Describer(model, variables, make_mesh(1, jax.devices()[:1]), batch_size=3)
    events, describe, gather = [], Describer._describe, inference.multihost_utils.process_allgather
    monkeypatch.setattr(Describer, "_describe", lambda self, batch, *args: (
        events.append(("dispatch", batch.start)), describe(self, batch, *args))[1])
    monkeypatch.setattr(inference.multihost_utils, "process_allgather", lambda array, tiled: (
        events.append(("gather", array.shape[0])), gather(array, tiled=tiled))[1])
    ours = describer(items, frames)
    assert events == [("dispatch", 0), ("dispatch", 3), ("gather", 3), ("dispatch", 6), ("gather", 3),
                      ("gather", 3)]
    np.testing.assert_allclose(ours, _direct(model, variables, frames, items), atol=1e-6, rtol=0)


@pytest.mark.slow
def test_windows_encode_each_frame_once_and_equal_the_plain_path(model_and_variables):
    model, variables = model_and_variables
    frames = Frames(21, seed=1)
    keys = list(frames.frames)
    items = _windows([keys[:12], keys[12:]])  # two traversals: 8 + 5 windows of 5
    eight = Describer(model, variables, batch_size=4)
    ours = eight(items, frames)
    assert eight.stats["dino_frames"] == 21 and sorted(set(frames.loaded)) == keys
    one = Describer(model, variables, make_mesh(1, jax.devices()[:1]), batch_size=4)
    np.testing.assert_allclose(ours, one(items, frames), atol=1e-6, rtol=0)  # the frame cache on one device
    plain = one(items, frames, reuse_frames=False)
    np.testing.assert_allclose(eight(items, frames, reuse_frames=False), plain, atol=1e-6, rtol=0)  # sequences
    np.testing.assert_allclose(ours, plain, atol=2e-6, rtol=0)
    np.testing.assert_allclose(ours, _direct(model, variables, frames, items), atol=2e-6, rtol=0)
    # Any order gives the same descriptors (frames are then encoded again when they have left the cache).
    order = np.random.default_rng(0).permutation(len(items))
    shuffled = eight([items[i] for i in order], frames)
    np.testing.assert_allclose(shuffled, ours[order], atol=2e-6, rtol=0)
    assert eight.stats["dino_frames"] >= 21
    twice = eight(items[:8] * 2, frames)  # the second batch finds all its frames cached: nothing to encode
    assert eight.stats["dino_frames"] == 12
    np.testing.assert_allclose(twice, np.concatenate([ours[:8]] * 2), atol=2e-6, rtol=0)
    assert eight.programs["encode_into"]._cache_size() == eight.programs["from_cache"]._cache_size() == 1


@pytest.mark.slow
def test_sliding_windows_of_a_video_as_the_search_makes_them(model_and_variables):
    model, variables = model_and_variables
    frames = Frames(11, seed=2)
    items = make_items(list(frames.frames), 5)
    assert items[0] == ["f02", "f00", "f01", "f03", "f04"] and len(items) == 7
    one = Describer(model, variables, make_mesh(1, jax.devices()[:1]), batch_size=4)
    ours = one(items, frames)
    np.testing.assert_allclose(ours, _direct(model, variables, frames, items), atol=2e-6, rtol=0)
    # 7 windows of 5: 35 DINOv2 passes one window at a time, 11 here. Batches of 4 windows: frames 0-7 in two
    # chunks of 4, then frames 8-10 and one padding copy.
    assert one.stats["dino_frames"] == 11 and len(frames.loaded) == 8 + 4


def test_frame_cache_plan_reuses_slots_least_recently_used():
    items = _windows([[f"f{i:02d}" for i in range(9)]], length=3)  # 7 windows
    plan = plan_frame_cache(items, batch_size=2)
    assert [b.frames_encoded for b in plan] == [4, 2, 2, 1]  # 9 frames, each once
    first = plan[0]
    assert [(keys, slots.tolist()) for keys, slots in first.chunks] == [(("f01", "f00"), [0, 1]),
                                                                       (("f02", "f03"), [2, 3])]  # chunks of 2
    assert first.rows.tolist() == [[0, 1, 2], [2, 0, 3]]
    last = plan[-1]  # one window, padded with a copy of its rows; one new frame, the rest to the spare slot 6
    assert last.count == 1 and last.rows[0].tolist() == last.rows[1].tolist()
    assert last.chunks[0][0] == ("f08",) and last.chunks[0][1].tolist() == [last.chunks[0][1][0], 6]
    assert plan[1].chunks[0][1].tolist() == [4, 5]  # the slots never used go first
    cached = {key: slot for b in plan for keys, slots in b.chunks for key, slot in zip(keys, slots)}
    assert [cached[k] for k in items[-1]] == last.rows[0].tolist()


def test_loaded_batches_give_each_process_its_rows():
    frames = Frames(5)
    items = [(k,) for k in frames.frames]
    plan = plan_batches(len(items), 4)
    second_half = list(loaded_batches(plan, items, frames, 4, slice(2, 4)))
    assert [b.count for b in plan] == [4, 1]
    np.testing.assert_array_equal(second_half[0]["images"][:, 0], np.stack([frames.frames[k] for k in ("f02", "f03")]))
    np.testing.assert_array_equal(second_half[1]["images"][:, 0], np.stack([frames.frames["f04"]] * 2))  # padding


@pytest.mark.slow
def test_msls_sequences_encode_each_frame_once_with_the_plain_path_recall(model_and_variables, tmp_path):
    model, variables = model_and_variables
    write_msls(tmp_path / "msls", cities=("cph", "sf"), frames=12, spacing=6.0, sequence_length=12, size_hw=(H, W))
    places = load_dataset("msls_val_seq", tmp_path, 5)
    describer = Describer(model, variables, batch_size=4)
    reused = evaluate_places(describer, places, (H, W), ks=(1, 5))
    frames = {k for part in (places.database, places.queries) for item in part for k in item}
    assert reused["metrics"]["dino_frames"] == len(frames) < 5 * (len(places.database) + len(places.queries))

    load = LoadFrames(places.root, (H, W))
    database = describer(places.database, load, reuse_frames=False)
    queries = describer(places.queries, load, reuse_frames=False)
    assert describer.stats["dino_frames"] == 5 * len(places.queries)
    plain = score(places, database, queries, ks=(1, 5))
    # The cache path is another program: its descriptors agree within rounding, its ranking up to ties.
    assert_same_neighbours(*[(o["distances"], o["predictions"]) for o in (reused, plain)])
    recall = recall_at_k(reused["predictions"], places.positives, (1, 5))
    assert [reused["metrics"][f"R@{k}"] for k in (1, 5)] == [100 * recall[k] for k in (1, 5)]


def test_resident_search_equals_streaming_search_on_eight_devices():
    rng = np.random.default_rng(0)
    database = rng.normal(size=(1003, 24)).astype(np.float32)
    database[500] = database[20]  # an exact tie: the lower index first
    queries = np.concatenate([rng.normal(size=(37, 24)), database[[20, 999]] + 1e-3]).astype(np.float32)
    streamed = search(queries, database, 10, chunk_size=256, backend="jax")
    resident_d, resident_i = resident_search(queries, database, 10, query_block=16)
    assert_same_neighbours((resident_d, resident_i), streamed)
    assert resident_i[37, :2].tolist() == [20, 500] and resident_i[38, 0] == 999
    assert len(jax.local_devices()) == 8
    half = database.astype(np.float16)  # float16 stays float16 on the devices
    assert_same_neighbours(resident_search(queries, half, 10), search(queries, half, 10, backend="jax"))
