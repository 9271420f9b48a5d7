"""faiss IVF-Flat, IVF-PQ and HNSW indexes against exact search on clustered descriptors, and their files."""

import numpy as np
import pytest

from unipr3d_jax.retrieval import brute_force_search
from unipr3d_jax.retrieval.approximate import ApproximateIndex, IndexSettings

pytest.importorskip("faiss", reason="the faiss extra (pip install 'unipr3d-jax[faiss]') is not installed")


def _clustered(count=3000, dim=32, seed=0):
    """Unit rows around 50 centres, as place descriptors cluster; the queries are perturbed database rows."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(50, dim))
    rows = centres[rng.integers(0, 50, count)] + 0.3 * rng.normal(size=(count, dim))
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    queries = rows[rng.choice(count, 200, replace=False)] + 0.05 * rng.normal(size=(200, dim))
    return rows.astype(np.float32), queries.astype(np.float32)


def _recall_against_exact(found, exact):
    return np.mean([len(set(f) & set(e)) / len(e) for f, e in zip(found, exact)])


def test_ivf_flat_visiting_every_cell_is_exact_search():
    database, queries = _clustered()
    index = ApproximateIndex.build(database, IndexSettings(kind="ivf_flat", nlist=16), chunk_size=700)
    distances, indices = index.search(queries, 10, nprobe=16)
    exact_distances, exact_indices = brute_force_search(queries, database, 10)
    np.testing.assert_array_equal(indices, exact_indices)
    np.testing.assert_allclose(distances, exact_distances, rtol=1e-5, atol=1e-5)
    scattered = np.random.default_rng(1).normal(size=(2000, 32)).astype(np.float32)  # neighbours across cells
    index = ApproximateIndex.build(scattered, IndexSettings(kind="ivf_flat", nlist=16))
    _, exact_indices = brute_force_search(scattered[:100], scattered, 10)
    assert _recall_against_exact(index.search(scattered[:100], 10, nprobe=1)[1], exact_indices) < 0.9


@pytest.mark.parametrize("settings,least_recall", [
    (IndexSettings(kind="hnsw", hnsw_m=16, ef_search=64), 0.95),  # 1.0 measured
    (IndexSettings(kind="ivf_pq", nlist=16, pq_m=8, nprobe=8), 0.55),  # 0.64 measured
])
def test_approximate_indexes_recall_most_exact_neighbours(settings, least_recall):
    database, queries = _clustered()
    index = ApproximateIndex.build(database, settings)
    _, exact = brute_force_search(queries, database, 10)
    assert _recall_against_exact(index.search(queries, 10)[1], exact) >= least_recall
    assert index.rows == len(database)
    if settings.kind == "ivf_pq":  # 8 one-byte codes and an 8-byte id per row, and the quantizers
        assert index.bytes_per_row() < database.shape[1] * 4 / 2


def test_an_index_trained_on_other_rows_holds_the_database():
    database, _ = _clustered(count=200)
    training, queries = _clustered(count=2000, seed=1)  # more rows than the database has to train 256-code PQ
    index = ApproximateIndex.build(database, IndexSettings(kind="ivf_flat", nlist=8), train=training)
    assert index.rows == 200
    np.testing.assert_array_equal(index.search(queries, 5, nprobe=8)[1], brute_force_search(queries, database, 5)[1])
    assert ApproximateIndex.build(database, IndexSettings(kind="ivf_pq", nlist=8, pq_m=8), train=training).rows == 200


def test_a_saved_index_reads_back_with_its_settings(tmp_path):
    database, queries = _clustered(count=1000)
    settings = IndexSettings(kind="ivf_pq", nlist=8, pq_m=4, nprobe=3, train_size=600)
    index = ApproximateIndex.build(database, settings)
    index.save(tmp_path / "index.safetensors")
    again = ApproximateIndex.load(tmp_path / "index.safetensors")
    assert again.settings == settings and again.rows == 1000
    for a, b in zip(again.search(queries, 5), index.search(queries, 5)):
        np.testing.assert_array_equal(a, b)  # one index, one program
    assert [p.name for p in tmp_path.iterdir()] == ["index.safetensors"]


def test_bad_index_settings_and_files_are_refused(tmp_path):
    database, queries = _clustered(count=400)
    with pytest.raises(ValueError, match="nlist=1024 IVF cells need at least as many training rows; there are 400"):
        ApproximateIndex.build(database, IndexSettings(kind="ivf_flat"))
    with pytest.raises(ValueError, match="pq_bits=10 codes need at least 1024 training rows; there are 400"):
        ApproximateIndex.build(database, IndexSettings(kind="ivf_pq", nlist=4, pq_m=4, pq_bits=10))
    with pytest.raises(ValueError, match="pq_m: must divide the descriptor dimension 32, got 5"):
        ApproximateIndex.build(database, IndexSettings(kind="ivf_pq", nlist=4, pq_m=5))
    with pytest.raises(ValueError, match=r"kind: must be one of \('exact', 'ivf_flat', 'ivf_pq', 'hnsw'\), got 'lsh'"):
        ApproximateIndex.build(database, IndexSettings(kind="lsh"))
    with pytest.raises(ValueError, match="nprobe: must be a positive integer, got 0"):
        ApproximateIndex.build(database, IndexSettings(kind="ivf_flat", nlist=4, nprobe=0))
    sparse = ApproximateIndex.build(database[:60], IndexSettings(kind="ivf_flat", nlist=30))
    with pytest.raises(ValueError, match=r"queries found fewer than k=10 neighbours; raise nprobe \(it visited 1 of "
                                         r"30 cells\)"):
        sparse.search(queries, 10, nprobe=1)
    with pytest.raises(ValueError, match=r"k must be in 1\.\.60"):
        sparse.search(queries, 61)
    with pytest.raises(ValueError, match="query dimension 5 differs from the index's 32"):
        sparse.search(queries[:, :5], 3)
    (tmp_path / "index.safetensors").write_bytes(b"no index")
    with pytest.raises(ValueError, match="index.safetensors: not an approximate index file"):
        ApproximateIndex.load(tmp_path / "index.safetensors")
    with pytest.raises(FileNotFoundError, match="absent.safetensors: no index file there"):
        ApproximateIndex.load(tmp_path / "absent.safetensors")
