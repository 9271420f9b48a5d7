"""Recall@k on hand-worked cases, and chunked, sharded search against brute force."""

import jax
import numpy as np
import pytest

from unipr3d_jax.retrieval import DescriptorStore, brute_force_search, recall_at_k, search


def test_recall_on_a_worked_example():
    predictions = np.array([[4, 2, 9], [1, 0, 3], [7, 8, 5], [6, 6, 6]])
    positives = [np.array([2]), np.array([1, 3]), np.array([5]), np.array([], np.int64)]
    # query 0 hits at rank 2, query 1 at rank 1, query 2 at rank 3, query 3 has no positive (a miss).
    assert recall_at_k(predictions, positives, ks=(1, 2, 3)) == {1: 0.25, 2: 0.5, 3: 0.75}
    with pytest.raises(ValueError, match="needs at least 5 predictions"):
        recall_at_k(predictions, positives, ks=(5,))


def test_ties_go_to_the_lower_database_index():
    database = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0]])
    distances, indices = search(np.array([[1.0, 0.0], [0.0, 1.0]]), database, k=3, chunk_size=2)
    assert indices.tolist() == [[0, 2, 1], [1, 3, 0]]
    np.testing.assert_allclose(distances[:, :2], 0.0, atol=1e-6)


@pytest.mark.parametrize("chunk_size, device_count", [(10**6, 1), (37, 1), (37, 8), (64, 3)])
def test_search_equals_brute_force(chunk_size, device_count):
    rng = np.random.default_rng(0)
    database = rng.normal(size=(500, 24)).astype(np.float32)
    queries = rng.normal(size=(21, 24)).astype(np.float32)
    distances, indices = search(queries, database, k=7, chunk_size=chunk_size, devices=jax.devices()[:device_count])
    reference_distances, reference_indices = brute_force_search(queries, database, 7)
    np.testing.assert_array_equal(indices, reference_indices)
    np.testing.assert_allclose(distances, reference_distances, rtol=1e-4, atol=1e-4)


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
    _, from_float16 = search(queries, stored, k=5, chunk_size=50)
    _, from_float32 = search(queries, database, k=5, chunk_size=50)
    np.testing.assert_array_equal(from_float16, from_float32)
    assert (from_float16[:, 0] == np.arange(0, 300, 7)).all()
    _, from_slice = search(queries[3:], stored[21:], k=2, chunk_size=50)  # a slice of the mapping
    assert (from_slice[:, 0] == np.arange(21, 300, 7) - 21).all()


def test_store_refuses_overflow_and_short_files(tmp_path):
    store = DescriptorStore(tmp_path / "x.npy", 3, 2)
    store.append(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="4 rows exceed the declared 3"):
        store.append(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="2 of 3 rows written"):
        store.close()
