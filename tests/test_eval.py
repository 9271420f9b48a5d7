"""eval.py end to end on a generated dataset with the tiny reference model, and on precomputed descriptors; the
expected neighbours are found here by brute force and the recall counted from them, independently of the evaluation
code."""

import functools
import json
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from numerics import FLOAT32_ATOL, assert_same_neighbours

from unipr3d_jax import load_unipr3d
from unipr3d_jax.config_files import load_config_file
from unipr3d_jax.convert import main as convert_main
from unipr3d_jax.data import PlaceSet
from unipr3d_jax.data.decode import load_image
from unipr3d_jax.data.pipelines import LoadFrames
from unipr3d_jax.data.salad_lists import nordland
from unipr3d_jax.data.synthetic import write_vg
from unipr3d_jax.data.vg_format import tokyo247
from unipr3d_jax.evaluation import write_challenge_submission
from unipr3d_jax.eval_command import _runs, run
from unipr3d_jax.inference import Describer

REPO = Path(__file__).parent.parent


def eval_config(datasets: str):
    return load_config_file(f"{REPO / 'configs' / 'eval.py'}:{datasets}")


def _brute_force(database, queries, k):
    """float64 squared distances and the k nearest, in the order of the evaluation's predictions."""
    database, queries = np.asarray(database, np.float64), np.asarray(queries, np.float64)
    distances = (queries ** 2).sum(1)[:, None] - 2 * queries @ database.T + (database ** 2).sum(1)[None]
    nearest = np.argpartition(distances, k - 1, axis=1)[:, :k]  # a full sort of Nordland's rows took 20 s
    nearest_distances = np.take_along_axis(distances, nearest, axis=1)
    ranking = np.take_along_axis(nearest, np.lexsort((nearest, nearest_distances), axis=1), axis=1)  # ties by index
    return np.take_along_axis(distances, ranking, axis=1), ranking


def _recall(predictions, positives, ks):
    return {k: 100.0 * np.mean([np.isin(predictions[i, :k], p).any() for i, p in enumerate(positives)]) for k in ks}


def _check_against_brute_force(workdir, name, results, database, queries, positives, ks, rtol=1e-5):
    """The saved neighbours are the brute-force ones up to ties, and the reported recall is theirs."""
    saved = np.load(workdir / f"{name}_predictions.npz")
    assert_same_neighbours((saved["distances"], saved["predictions"]),
                           _brute_force(database, queries, saved["predictions"].shape[1]), rtol)
    expected = _recall(saved["predictions"], positives, ks)
    assert {k: results[f"R@{k}"] for k in ks} == pytest.approx(expected, abs=1e-9)
    return saved["predictions"]


@pytest.mark.slow
def test_precomputed_descriptors_on_the_bundled_nordland_lists(tmp_path):
    places = nordland("unused")
    rng = np.random.default_rng(0)
    database = rng.normal(size=(len(places.database), 8)).astype(np.float32)
    queries = rng.normal(size=(len(places.queries), 8)).astype(np.float32)
    queries[::2] = database[10 * np.arange(0, len(queries), 2)] + 0.01  # every other query finds its frame
    np.savez(tmp_path / "descriptors.npz", database=database, queries=queries)
    config = eval_config("nordland")
    config.descriptors, config.workdir = str(tmp_path / "descriptors.npz"), str(tmp_path / "out")
    results = run(config)["nordland"]
    stored = json.loads((tmp_path / "out" / "results.json").read_text())["nordland"]
    assert all(stored[f"R@{k}"] == results[f"R@{k}"] for k in (1, 5, 10))
    check = functools.partial(_check_against_brute_force, name="nordland", database=database, queries=queries,
                              positives=places.positives, ks=(1, 5, 10))
    predictions = check(tmp_path / "out", results=stored)
    assert 50.0 <= stored["R@1"] < 52.0 and stored["num_queries"] == 2760 and stored["num_database"] == 27592
    assert predictions.shape == (2760, 25) and (predictions[0::2, 0] == 10 * np.arange(0, 2760, 2)).all()
    assert stored["search_backend"] == "faiss"  # the default on CPU with faiss installed (the dev extra)
    config.search_backend, config.workdir = "jax", str(tmp_path / "jax")
    check(tmp_path / "jax", results=run(config)["nordland"])
    config.search_mode, config.workdir = "resident", str(tmp_path / "resident")  # the database over 8 devices
    check(tmp_path / "resident", results=run(config)["nordland"])


@pytest.mark.slow
def test_eval_cli_end_to_end_with_the_tiny_model(tmp_path, fixtures_dir):
    size = (70, 112)
    checkpoint = tmp_path / "model"
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(checkpoint), "--dino-num-heads", "4"]) == 0
    write_vg(tmp_path / "data" / "tokyo247", database=10, queries=4, spacing=8.0, size_hw=size)
    own = tmp_path / "data" / "tokyo247" / "images" / "test"  # the same images as a user's own "@" folders
    command = [sys.executable, "eval.py", "--config", "configs/eval.py:tokyo247,folders",
               f"--config.checkpoint={checkpoint}", f"--config.data_root={tmp_path / 'data'}",
               f"--config.workdir={tmp_path / 'out'}", f"--config.database_folder={own / 'database'}",
               f"--config.queries_folder={own / 'queries'}", "--config.positive_radius=25",
               "--config.image_size=(70, 112)", "--config.batch_size=3", "--config.top_k=10",
               "--config.save_predictions=3"]
    finished = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600, check=False)
    assert finished.returncode == 0, finished.stderr[-3000:]
    assert "tokyo247" in finished.stdout and "R@1" in finished.stdout
    # Quiet by default: no INFO line of JAX, Orbax or faiss (absl's format: I<month><day> <time> ...).
    assert not re.search(r"^I\d{4} ", finished.stderr, re.M) and "swigfaiss" not in finished.stderr, finished.stderr
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    stored = results["tokyo247"]
    assert {k: results["folders"][f"R@{k}"] for k in (1, 5, 10)} == {k: stored[f"R@{k}"] for k in (1, 5, 10)}

    places = tokyo247(tmp_path / "data" / "tokyo247")
    model, variables = load_unipr3d(checkpoint)

    forward = jax.jit(model.apply)

    def describe(items):
        images = np.stack([[load_image(places.root / p, size) for p in item] for item in items])
        return np.asarray(forward(variables, images))

    assert stored["num_database"] == 10 and stored["num_queries"] == 4 and stored["descriptor_dim"] == 352
    database = describe(places.database)  # by another program than eval.py's
    _check_against_brute_force(tmp_path / "out", "tokyo247", stored, database, describe(places.queries),
                               places.positives, (1, 5, 10))
    np.testing.assert_allclose(np.load(tmp_path / "out" / "tokyo247_database.npy"), database, atol=FLOAT32_ATOL)
    _check_prediction_images(tmp_path / "out" / "folders_predictions", places,
                             np.load(tmp_path / "out" / "folders_predictions.npz")["predictions"])


@pytest.mark.slow
def test_eval_with_a_pca_projection_and_an_ivf_pq_index(tmp_path, fixtures_dir):
    """The projection is fitted on the database (numpy's PCA of the stored descriptors to 1e-5, up to sign), the
    index is built over the projected database and saved, and the recall is that of its neighbours."""
    from unipr3d_jax.retrieval.approximate import ApproximateIndex
    from unipr3d_jax.retrieval.projection import load_projection

    size = (42, 56)
    checkpoint = tmp_path / "model"
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(checkpoint), "--dino-num-heads", "4"]) == 0
    write_vg(tmp_path / "data" / "tokyo247", database=40, queries=6, spacing=8.0, size_hw=size)
    out = tmp_path / "out"

    def tokyo_config(workdir):
        config = eval_config("tokyo247")
        config.checkpoint, config.data_root, config.workdir = str(checkpoint), str(tmp_path / "data"), str(workdir)
        config.image_size, config.batch_size, config.top_k = size, 8, 10
        return config

    config = tokyo_config(out)
    config.projection.update(dim=16, whiten=True)
    config.index.update(kind="ivf_pq", nlist=4, pq_m=4, pq_bits=4, nprobe=4)
    run(config)
    stored = json.loads((out / "results.json").read_text())["tokyo247"]
    assert (stored["full_dim"], stored["descriptor_dim"], stored["search_backend"]) == (352, 16, "ivf_pq")
    assert stored["projection_whitened"] and stored["projection_samples"] == 40

    full = np.load(out / "tokyo247_database.npy")
    projection = load_projection(out / "tokyo247_projection.safetensors")
    centred = full.astype(np.float64) - full.astype(np.float64).mean(axis=0)
    _, singular, axes = np.linalg.svd(centred, full_matrices=False)
    reference = centred @ axes[:16].T / (singular[:16] / np.sqrt(len(full) - 1))
    reference /= np.linalg.norm(reference, axis=1, keepdims=True)
    projected = np.load(out / "tokyo247_database_projected.npy")
    signs = np.sign((projected * reference).sum(axis=0))
    np.testing.assert_allclose(projected * signs, reference, rtol=1e-5, atol=1e-5 * np.abs(reference).max())

    index = ApproximateIndex.load(out / "tokyo247_index.safetensors")
    assert index.settings.kind == "ivf_pq" and index.rows == 40
    saved = np.load(out / "tokyo247_predictions.npz")
    queries = projection(np.load(out / "tokyo247_queries.npy"))
    distances, predictions = index.search(queries, 10)
    np.testing.assert_array_equal(predictions, saved["predictions"])  # the same index searched by the same code
    np.testing.assert_allclose(distances, saved["distances"], rtol=1e-6)  # this process's projection of the queries
    places = tokyo247(tmp_path / "data" / "tokyo247")
    assert {k: stored[f"R@{k}"] for k in (1, 5, 10)} == pytest.approx(_recall(predictions, places.positives,
                                                                               (1, 5, 10)), abs=1e-9)

    # The fitted projection applied as descriptors come out: the stores hold 16 values a row; exact search.
    compact = tmp_path / "compact"
    config = tokyo_config(compact)
    config.projection.file = str(out / "tokyo247_projection.safetensors")
    run(config)
    stored = json.loads((compact / "results.json").read_text())["tokyo247"]
    assert (stored["descriptor_dim"], stored["search_backend"]) == (16, "faiss")
    database = np.load(compact / "tokyo247_database.npy")
    np.testing.assert_allclose(database, projected, rtol=0, atol=FLOAT32_ATOL)
    _check_against_brute_force(compact, "tokyo247", stored, database, np.load(compact / "tokyo247_queries.npy"),
                               places.positives, (1, 5, 10))


def _check_prediction_images(folder, places, predictions):
    """Three images (the first three queries), each query and its 10 predictions, bordered by the ground truth."""
    from unipr3d_jax.data.decode import read_rgb
    from unipr3d_jax.match_grids import BORDER, CORRECT, TILE_WH, WRONG

    files = sorted(folder.glob("*.jpg"))
    assert [f.name[:6] for f in files] == ["000000", "000001", "000002"]
    tile_width = TILE_WH[0] + 2 * BORDER
    for q, path in enumerate(files):
        grid = read_rgb(path).astype(np.float64)
        assert grid.shape[1] == 11 * tile_width
        for rank, j in enumerate(predictions[q, :10], start=1):
            corner = grid[BORDER // 2, rank * tile_width + BORDER // 2]
            expected = CORRECT if j in places.positives[q] else WRONG
            assert np.abs(corner - expected).max() < 40, (q, rank, corner, expected)
    verdicts = {bool(j in places.positives[q]) for q in range(3) for j in predictions[q, :10]}
    assert verdicts == {True, False}  # both borders were checked


def test_search_and_projection_settings_are_checked_naming_their_keys():
    from unipr3d_jax.eval_settings import check_config

    config = eval_config("nordland")
    config.search_mode, config.chunk_size = "resident", 0
    config.index.kind, config.index.nprobe = "hnsw", 0
    config.projection.dim, config.projection.fit = -1, "descriptors.txt"
    with pytest.raises(ValueError) as refused:
        check_config(config)
    for expected in ("config.chunk_size: must be a positive integer, got 0",
                     "config.index.nprobe: must be a positive integer, got 0",
                     "config.index.kind: 'hnsw' is searched by faiss; search_mode 'resident' is exact search",
                     "config.projection.dim: must be a number of dimensions (0: none), got -1",
                     "config.projection.fit: 'database' or a .npy file of descriptors, got 'descriptors.txt'"):
        assert expected in str(refused.value)
    config = eval_config("nordland")
    config.projection.dim, config.projection.file = 8, "fitted.safetensors"
    with pytest.raises(ValueError, match="config.projection.file: a fitted projection has its own dimension"):
        check_config(config)


def test_challenge_submission_format(tmp_path):
    places = PlaceSet("msls_test", tmp_path, (("test/a/database/images/dbA.jpg",), ("test/a/database/images/dbB.jpg",)),
                      (("test/a/query/images/qA.jpg",),), None)
    write_challenge_submission(tmp_path / "sub.txt", places, np.array([[1, 0]]))
    assert (tmp_path / "sub.txt").read_text() == "qA dbB dbA\n"


@pytest.mark.slow
def test_eval_on_generated_msls_sequences(tmp_path, fixtures_dir):
    size = (70, 112)
    checkpoint = tmp_path / "model"
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(checkpoint), "--dino-num-heads", "4"]) == 0
    from unipr3d_jax.data.synthetic import write_msls

    write_msls(tmp_path / "data" / "msls", cities=("cph", "sf"), frames=8, spacing=6.0, sequence_length=8,
               size_hw=size)
    config = eval_config("msls_val_seq")
    config.checkpoint, config.data_root, config.workdir = str(checkpoint), str(tmp_path / "data"), str(tmp_path / "o")
    config.image_size, config.batch_size, config.top_k, config.ks = size, 2, 6, (1, 5)
    stored = run(config)["msls_val_seq"]

    from unipr3d_jax.data.msls import VAL_CITIES, msls_places

    places = msls_places(tmp_path / "data" / "msls", VAL_CITIES, length=5)
    model, variables = load_unipr3d(checkpoint)

    forward = jax.jit(model.apply)

    def describe(items):  # each item is a 5-frame sequence, anchor first
        images = np.stack([[load_image(places.root / p, size) for p in item] for item in items])
        return np.asarray(forward(variables, images))

    assert stored["num_database"] == len(places.database) == 8 and stored["num_queries"] == len(places.queries)
    _check_against_brute_force(tmp_path / "o", "msls_val_seq", stored, describe(places.database),
                               describe(places.queries), places.positives, (1, 5))

    # One compilation for every pass: batches are padded to a fixed shape (8 items in batches of 3 rounded up to
    # the 8 devices). The windows share frames, so they run through the frame cache.
    # The programs are shared by every equal model in this process, so earlier tests may have compiled some already.
    describer = Describer(model, variables, batch_size=3)
    load = LoadFrames(places.root, size)
    before = {name: p._cache_size() for name, p in describer.programs.items()}
    describer(places.database, load)
    compiled = {name: p._cache_size() for name, p in describer.programs.items()}
    describer(places.queries, load)
    describer(places.database, load)
    assert {name: p._cache_size() for name, p in describer.programs.items()} == compiled
    assert all(compiled[name] - before[name] <= 1 for name in ("encode_into", "from_cache"))
    assert compiled["encode_into"] >= 1 and compiled["from_cache"] >= 1


def test_sequence_length_sweep_expands_only_sequence_sets():
    config = eval_config("nordland,nordland_seq,oxford1")
    config.sequence_lengths = (3, 5, 10, 15)
    assert list(_runs(config)) == [("nordland", "nordland", 5)] + [
        (f"{name}@{n}", name, n) for name in ("nordland_seq", "oxford1") for n in (3, 5, 10, 15)]


def registry_rows() -> list[str]:
    from unipr3d_jax.data.registry import DATASETS

    return [f"| `{name}` | `{spec.folder}/` | {'sequences' if spec.sequences else 'single images'} | "
            f"{spec.positives} |" for name, spec in DATASETS.items()]


def test_documented_dataset_table_is_the_registry():
    readme = (REPO / "docs" / "evaluation.md").read_text()
    table = readme[readme.index("| name | folder under `data_root` |"):].split("\n\n")[0].splitlines()[2:]
    assert table == registry_rows()
