"""TFDS builds of the training sets: written without TensorFlow, read by the same pipelines with the same results."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from unipr3d_jax.data import DatasetError
from unipr3d_jax.data.build_tfds import build
from unipr3d_jax.data.build_tfds import main as build_main
from unipr3d_jax.data.gsv_cities import gsv_places
from unipr3d_jax.data.image_records import RecordImages
from unipr3d_jax.data.pipelines import gsv_batches, to_iterator
from unipr3d_jax.config_files import load_config_file
from unipr3d_jax.data.synthetic import write_gsv_cities, write_msls
from unipr3d_jax.training.data import TrainingData

SIZE = (56, 70)
CITIES = ("Bangkok", "London")
REPO = Path(__file__).parent.parent


def _build(dataset, folder, out):
    """The build command in its own process, which must not import TensorFlow."""
    script = ("import sys; from unipr3d_jax.data.build_tfds import main; code = main(sys.argv[1:]); "
              "assert 'tensorflow' not in sys.modules; sys.exit(code)")
    return subprocess.run([sys.executable, "-c", script, dataset, "--manual-dir", str(folder), "--data-dir", str(out)],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def gsv(tmp_path_factory):
    """A generated GSV-Cities folder with one truncated image, and its TFDS build."""
    root = tmp_path_factory.mktemp("tfds")
    write_gsv_cities(root / "gsv", cities=CITIES, places=6, size_hw=(70, 98))
    broken = sorted((root / "gsv" / "Images" / "London").iterdir())[5]
    broken.write_bytes(broken.read_bytes()[:300])  # kept as it is by the build, refused when decoded
    built = _build("gsv_cities", root / "gsv", root / "built")
    assert built.returncode == 0, built.stderr[-2000:]
    return root / "gsv", root / "built" / "gsv_cities" / "1.0.0", broken.relative_to(root / "gsv").as_posix()


def test_the_build_keeps_every_image_byte_for_byte(gsv):
    folder, build, _ = gsv
    records = RecordImages(build)
    paths = (build / "tables" / "paths.txt").read_text().splitlines()
    assert len(paths) == 2 * 6 * 4 and paths == sorted(paths)
    assert all(records.image_bytes(p) == (folder / p).read_bytes() for p in paths)
    assert list(build.glob("gsv_cities-train.array_record-*"))


def test_records_give_the_folder_batches(gsv):
    folder, build, broken = gsv
    records = RecordImages(build)
    places = gsv_places(folder, CITIES)
    assert gsv_places(records.tables_root, CITIES, exists=records.has) == places
    for policy in ("skip", "raise"):
        from_folder = gsv_batches(places, folder, SIZE, 2, seed=3, on_bad_image=policy)
        from_records = gsv_batches(places, records, SIZE, 2, seed=3, on_bad_image=policy)
        if policy == "raise":
            with pytest.raises(DatasetError, match=broken):
                [b["labels"] for b in from_records]
            continue
        batches = list(zip(from_folder, from_records))
        assert len(batches) == 5  # 12 places less the one with the truncated image, 2 per batch, remainder dropped
        for a, b in batches:
            np.testing.assert_array_equal(a["images"], b["images"])
            np.testing.assert_array_equal(a["labels"], b["labels"])


@pytest.mark.slow
def test_two_worker_iterator_over_records_resumes_exactly(gsv):
    """Each spawned worker opens the build on its first read, from all its prefetch threads at once (once a
    deadlock in tensorflow_datasets' lazy imports: the workers hung)."""
    folder, build, _ = gsv
    records = RecordImages(build)
    places = {p: v for p, v in gsv_places(folder, CITIES).items() if not any("London" in x for x in v)}
    batches = gsv_batches(places, records, SIZE, 1, seed=5).repeat(3)  # the workers never run dry
    iterator = to_iterator(batches, workers=2, stall_timeout=120)
    [next(iterator) for _ in range(3)]
    state = iterator.get_state()
    expected = [next(iterator) for _ in range(4)]
    resumed = to_iterator(batches, workers=2, stall_timeout=120)
    resumed.set_state(state)
    for a, b in zip([next(resumed) for _ in range(4)], expected):
        np.testing.assert_array_equal(a["images"], b["images"])
        np.testing.assert_array_equal(a["labels"], b["labels"])


def _msls_sources(tmp_path):
    """The seq5:tiny training data of a generated MSLS city, from its folder and from its TFDS build."""
    write_msls(tmp_path / "msls", cities=("trondheim",), frames=40, spacing=3.0, sequence_length=20, size_hw=(70, 98))
    built = _build("msls", tmp_path / "msls", tmp_path / "tfds")
    assert built.returncode == 0, built.stderr[-2000:]
    config = load_config_file(f"{REPO / 'configs' / 'seq5.py'}:tiny")
    config.data.root, config.data.cities, config.data.image_size = str(tmp_path / "msls"), ("trondheim",), SIZE
    from_folder = TrainingData(config.data, config.batch_size, seed=1)
    config.data.source, config.data.tfds_dir = "tfds", str(tmp_path / "tfds" / "msls" / "1.0.0")
    return from_folder, TrainingData(config.data, config.batch_size, seed=1)


def test_msls_records_give_the_folder_training_tuples(tmp_path):
    from_folder, from_records = _msls_sources(tmp_path)
    assert from_records.train_set.places.database == from_folder.train_set.places.database
    pairs = list(zip(from_folder.epoch(0), from_records.epoch(0)))
    assert len(pairs) == from_folder.steps_per_epoch >= 2
    for a, b in pairs:
        np.testing.assert_array_equal(a["images"], b["images"])


@pytest.mark.slow
def test_mining_reads_the_records_as_it_reads_the_folder(tmp_path):
    import jax

    from unipr3d_jax.config import tiny_unipr3d
    from unipr3d_jax.model import init_unipr3d
    from unipr3d_jax.sharding import make_mesh
    from unipr3d_jax.training.mining import mine_negatives

    from_folder, from_records = _msls_sources(tmp_path)
    model, variables = init_unipr3d(tiny_unipr3d(depth=1, dino_depth=1), jax.random.key(0))
    mined = [mine_negatives(model, variables, make_mesh(), data.train_set, SIZE, 3, 8, 8, seed=0, epoch=0)
             for data in (from_folder, from_records)]
    np.testing.assert_array_equal(mined[0], mined[1])


def test_a_build_from_a_folder_missing_an_image_or_a_column_fails_naming_it(gsv, tmp_path, capsys):
    folder, _, _ = gsv
    shutil.copytree(folder, tmp_path / "gsv")
    missing = sorted((tmp_path / "gsv" / "Images" / "Bangkok").iterdir())[2]
    missing.unlink()
    assert build_main(["gsv_cities", "--manual-dir", str(tmp_path / "gsv"), "--data-dir", str(tmp_path / "out")]) == 1
    assert missing.name in capsys.readouterr().err
    shutil.copyfile(folder / missing.relative_to(tmp_path / "gsv"), missing)
    table = tmp_path / "gsv" / "Dataframes" / "London.csv"
    table.write_text(table.read_text().replace("panoid", "pano", 1))
    assert build_main(["gsv_cities", "--manual-dir", str(tmp_path / "gsv"), "--data-dir", str(tmp_path / "out2")]) == 1
    assert "London.csv: missing column(s) ['panoid']" in capsys.readouterr().err
    with pytest.raises(DatasetError, match="not a TFDS build"):
        RecordImages(tmp_path / "gsv")


def test_without_tensorflow_datasets_the_command_names_the_extra(tmp_path):
    from unipr3d_jax.data.build_tfds import DATASETS
    from unipr3d_jax.data.tfds_builders import BUILDERS

    assert tuple(BUILDERS) == DATASETS
    (tmp_path / "msls").mkdir()
    (tmp_path / "msls" / "train_val").mkdir()  # not empty: the folder check comes before the import
    script = ("import runpy, sys; sys.modules['tensorflow_datasets'] = None; sys.argv[0] = 'build_tfds'; "
              "runpy.run_module('unipr3d_jax.data.build_tfds', run_name='__main__')")
    finished = subprocess.run([sys.executable, "-c", script, "msls", "--manual-dir", str(tmp_path / "msls"),
                               "--data-dir", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert finished.returncode == 1 and "Traceback" not in finished.stderr, finished.stderr[-2000:]
    assert "pip install 'unipr3d-jax[tfds]'" in finished.stderr


def test_a_rebuild_reuses_an_identical_build_and_refuses_a_stale_one(tmp_path, capsys):
    write_gsv_cities(tmp_path / "gsv", cities=("London",), places=4, size_hw=(42, 56))
    assert build_main(["gsv_cities", "--manual-dir", str(tmp_path / "gsv"), "--data-dir", str(tmp_path / "b")]) == 0
    built = tmp_path / "b" / "gsv_cities" / "1.0.0"
    stamp = (built / "tables" / "paths.txt").stat().st_mtime_ns
    assert build_main(["gsv_cities", "--manual-dir", str(tmp_path / "gsv"), "--data-dir", str(tmp_path / "b")]) == 0
    assert (built / "tables" / "paths.txt").stat().st_mtime_ns == stamp  # nothing rewritten
    assert capsys.readouterr().out.splitlines()[-1] == (
        f"gsv_cities: up to date (built earlier from the same image paths, image sizes and modification times, and "
        f"byte-identical tables) {built}")
    image = sorted((tmp_path / "gsv" / "Images" / "London").iterdir())[2]
    image.write_bytes(image.read_bytes()[::-1])  # other contents under the same name and of the same size
    with pytest.raises(DatasetError, match=r"built earlier from other contents \(image sizes or modification times "
                                           r"\(tables/image_files.sha256: [0-9a-f]{64}\)\)"):
        build("gsv_cities", tmp_path / "gsv", tmp_path / "b")
    table = tmp_path / "gsv" / "Dataframes" / "London.csv"
    lines = table.read_text().splitlines()
    table.write_text("\n".join(lines[:-4]) + "\n")  # one place fewer
    with pytest.raises(DatasetError, match=r"built earlier from other contents \(16 images then, 12 now; "
                                           r"Dataframes/London.csv changed\)"):
        build("gsv_cities", tmp_path / "gsv", tmp_path / "b")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="the dataset folder is empty"):
        build("gsv_cities", tmp_path / "empty", tmp_path / "b")


def test_a_damaged_shard_is_named_and_skipped_like_a_bad_image(tmp_path):
    write_gsv_cities(tmp_path / "gsv", cities=("London",), places=6, size_hw=(42, 56))
    built, _ = build("gsv_cities", tmp_path / "gsv", tmp_path / "b")
    (shard,) = built.glob("*.array_record-*")
    damaged = bytearray(shard.read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF  # one byte changed in the middle
    shard.write_bytes(bytes(damaged))
    records = RecordImages(built)
    paths = (built / "tables" / "paths.txt").read_text().splitlines()
    with pytest.raises(DatasetError, match=rf"{shard}: record \d+ \(Images/London/.*\) of the TFDS build {built} "
                                           r"cannot be read \(Corrupted Riegeli"):
        [records.image_bytes(p) for p in paths]
    places = gsv_places(records.tables_root, ("London",), exists=records.has)
    assert list(gsv_batches(places, records, SIZE, 2, seed=3, on_bad_image="skip")) == []  # all skipped, none made up
