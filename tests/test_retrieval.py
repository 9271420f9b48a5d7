"""Recall@k on hand-worked cases, and chunked, sharded search against brute force."""

import jax
import numpy as np
import pytest
from numerics import assert_same_neighbours

from unipr3d_jax.retrieval import DescriptorStore, brute_force_search, recall_at_k, search, search_backend
from unipr3d_jax.retrieval.exact import query_block_for


def test_recall_on_a_worked_example():
    predictions = np.array([[4, 2, 9], [1, 0, 3], [7, 8, 5], [6, 6, 6]])
    positives = [np.array([2]), np.array([1, 3]), np.array([5]), np.array([], np.int64)]
    # query 0 hits at rank 2, query 1 at rank 1, query 2 at rank 3, query 3 has no positive (a miss).
    assert recall_at_k(predictions, positives, ks=(1, 2, 3)) == {1: 0.25, 2: 0.5, 3: 0.75}
    with pytest.raises(ValueError, match="needs at least 5 predictions"):
        recall_at_k(predictions, positives, ks=(5,))


@pytest.mark.parametrize("backend", ["jax", "faiss"])
def test_ties_go_to_the_lower_database_index(backend):
    database = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0], [1.0, 0.0]])
    distances, indices = search(np.array([[1.0, 0.0], [0.0, 1.0]]), database, k=3, chunk_size=2, backend=backend)
    assert indices.tolist() == [[0, 2, 5], [1, 3, 0]]
    np.testing.assert_allclose(distances[:, :2], 0.0, atol=1e-6)


@pytest.mark.parametrize("chunk_size, device_count, query_block", [(10**6, 1, None), (37, 1, 4), (37, 8, 1), (64, 3, 2),
                                                                    (5, 2, 3)])
def test_search_equals_brute_force(chunk_size, device_count, query_block):
    rng = np.random.default_rng(0)
    database = rng.normal(size=(500, 24)).astype(np.float32)
    queries = rng.normal(size=(21, 24)).astype(np.float32)
    distances, indices = search(queries, database, k=7, chunk_size=chunk_size, devices=jax.devices()[:device_count],
                                query_block=query_block, backend="jax")
    assert_same_neighbours((distances, indices), brute_force_search(queries, database, 7))


def test_faiss_backend_equals_brute_force_and_auto_picks_it_on_cpu():
    rng = np.random.default_rng(2)
    database = rng.normal(size=(700, 24)).astype(np.float32)
    queries = rng.normal(size=(33, 24)).astype(np.float32)
    distances, indices = search(queries, database, k=9, chunk_size=64, backend="faiss")
    assert_same_neighbours((distances, indices), brute_force_search(queries, database, 9))
    assert search_backend("auto") == "faiss" and search_backend("jax") == "jax"  # faiss is in the dev extra
    with pytest.raises(ValueError, match="apply to the JAX search backend"):
        search(queries, database, k=3, query_block=4, backend="faiss")
    with pytest.raises(ValueError, match="one of"):
        search_backend("annoy")


def test_query_blocks_bound_memory_by_the_chunk():
    assert query_block_for(65536) == 64 and query_block_for(10**9) == 1
    with pytest.raises(ValueError, match="query_block must be a positive integer"):
        search(np.zeros((2, 3)), np.zeros((5, 3)), k=1, query_block=0, backend="jax")


def test_float16_memory_mapped_database_keeps_the_neighbours(tmp_path):
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(300, 32)) * 10  # well separated descriptors
    database = (centres + rng.normal(size=centres.shape) * 0.01).astype(np.float32)
    store = DescriptorStore(tmp_path / "db.npy", len(database), 32, np.float16)
    for start in range(0, len(database), 64):
        store.append(database[start:start + 64])
    stored = store.close()
    assert stored.dtype == np.float16 and isinstance(stored, np.memmap)
    queries = centres[::7] + rng.normal(size=(len(centres[::7]), 32)) * 0.01
    from_float16 = search(queries, stored, k=5, chunk_size=50)
    assert_same_neighbours(from_float16, search(queries, database, k=5, chunk_size=50), rtol=1e-3)  # float16's error
    assert (from_float16[1][:, 0] == np.arange(0, 300, 7)).all()
    assert_same_neighbours(search(queries, stored, k=5, chunk_size=50, backend="jax"), from_float16)  # any CPU too
    _, from_slice = search(queries[3:], stored[21:], k=2, chunk_size=50)  # a slice of the mapping
    assert (from_slice[:, 0] == np.arange(21, 300, 7) - 21).all()


def test_store_refuses_overflow_and_short_files(tmp_path):
    store = DescriptorStore(tmp_path / "x.npy", 3, 2)
    store.append(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="4 rows exceed the declared 3"):
        store.append(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="2 of 3 rows written"):
        store.close()


def test_resident_search_refuses_a_database_over_the_devices_memory(monkeypatch):
    from unipr3d_jax.retrieval import memory, resident_search

    database = np.zeros((800, 16), np.float32)  # 100 rows of 64 bytes on each of 8 devices: 6,400 bytes a shard
    monkeypatch.setattr(memory, "free_device_bytes", lambda device: 19_000)  # CPU devices: less than three times that
    with pytest.raises(ValueError, match=r"search_mode 'resident': the database \(800 x 16\) needs 0.00 GiB on each "
                                         r"of 8 devices, over 1/3 of the 0.00 GiB free on the fullest; use "
                                         r"search_mode 'stream'"):
        resident_search(database[:3], database, 5)
    monkeypatch.setattr(memory, "free_device_bytes", lambda device: 19_200)
    assert resident_search(database[:3], database, 5)[1].shape == (3, 5)
    assert memory.free_device_bytes(jax.local_devices()[0]) > 0  # the host's share on CPU
