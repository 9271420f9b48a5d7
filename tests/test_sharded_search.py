"""Per-process database parts: which items each process keeps, and the merge of their top-k lists."""

import numpy as np
import pytest

from unipr3d_jax.retrieval import brute_force_search, search
from unipr3d_jax.retrieval.sharded import DatabaseShard, merge_lists, owned_items, search_shards, shard_store_path


def test_processes_keep_disjoint_items_that_cover_the_pass():
    parts = [owned_items(23, 6, slice(3 * i, 3 * i + 3)) for i in range(2)]  # batches of 6 over two processes
    assert parts[0].tolist() == [0, 1, 2, 6, 7, 8, 12, 13, 14, 18, 19, 20]
    assert parts[1].tolist() == [3, 4, 5, 9, 10, 11, 15, 16, 17, 21, 22]  # the last batch's padding is no item
    assert owned_items(23, 6, slice(0, 0)).size == 0
    assert shard_store_path("w/set_database.npy", 1, 4).as_posix() == "w/set_database.process-1-of-4.npy"


@pytest.mark.parametrize("processes", [2, 3])
def test_merged_per_process_lists_are_the_whole_search_ties_to_the_lower_index(processes):
    rng = np.random.default_rng(0)
    database = rng.normal(size=(300, 16))
    database[200:260] = database[:60]  # equal rows: ties that must go to the lower index
    queries = database[rng.choice(60, 20, replace=False)]
    batch = 4 * processes
    lists_d, lists_i = [], []
    for p in range(processes):
        items = owned_items(len(database), batch, slice(4 * p, 4 * p + 4))
        d, i = brute_force_search(queries, database[items], 10)
        lists_d.append(d)
        lists_i.append(items[i])
    distances, indices = merge_lists(np.stack(lists_d), np.stack(lists_i), 10)
    expected_d, expected_i = brute_force_search(queries, database, 10)
    np.testing.assert_array_equal(indices, expected_i)
    np.testing.assert_array_equal(distances, expected_d)  # the same float64 values, reordered


def test_a_whole_database_is_searched_as_it_is():
    rng = np.random.default_rng(1)
    database, queries = rng.normal(size=(50, 8)).astype(np.float32), rng.normal(size=(5, 8)).astype(np.float32)
    found = search_shards(queries, DatabaseShard.whole(database), 7, lambda q, rows, k: search(q, rows, k))
    for a, b in zip(found, search(queries, database, 7)):
        np.testing.assert_array_equal(a, b)  # one program, and no merge on one process
    with pytest.raises(ValueError, match=r"k=51 is larger than the database \(50 descriptors\)"):
        search_shards(queries, DatabaseShard.whole(database), 51, search)
