"""An evaluation run again in a finished workdir after its inputs, model, projection or stores changed: each change
is refused in one line naming what changed (never the old numbers), and once everything is as it was the rerun
resumes every item and gives the first run's results. The runs are eval.py's `run` in this process (eval.py prints
a refusal as "error: " and its message and exits with 2: test_reliability.py); a process each took 4 to 8 s here,
most of it starting up."""

import dataclasses
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from unipr3d_jax.config_files import load_config_file
from unipr3d_jax.convert import main as convert_main
from unipr3d_jax.data.synthetic import write_msls
from unipr3d_jax.eval_command import run
from unipr3d_jax.eval_settings import check_config
from unipr3d_jax.retrieval.projection import fit_projection, moments_of, save_projection

pytestmark = pytest.mark.slow
REPO = Path(__file__).parent.parent
SIZE = (42, 56)
NAME = "msls_val_seq"
REMEDY = "choose another workdir, or pass --config.resume=False to describe again"


def _projection(path: Path, seed: int, nan_in_mean: bool = False) -> None:
    rows = np.random.default_rng(seed).normal(size=(64, 352)).astype(np.float32)
    fitted = fit_projection(moments_of(rows), 8)
    if nan_in_mean:
        fitted = dataclasses.replace(fitted, mean=np.where(np.arange(352) == 7, np.nan, fitted.mean))
    save_projection(fitted, path)


@pytest.fixture(scope="module")
def world(tmp_path_factory, fixtures_dir):
    root = tmp_path_factory.mktemp("identity")
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(root / "model"),
                         "--dino-num-heads", "4"]) == 0
    for data, seed in (("data", 0), ("other_data", 1)):  # two worlds of the same size
        write_msls(root / data / "msls", cities=("cph", "sf"), frames=8, spacing=6.0, sequence_length=8,
                   size_hw=SIZE, seed=seed)
    _projection(root / "projection.safetensors", seed=0)
    return root


def _run(world: Path, data: str = "data") -> dict:
    """eval.py's results for this world, as `eval.py --config configs/eval.py:msls_val_seq --config.checkpoint=...`
    gives them."""
    config = load_config_file(f"{REPO / 'configs' / 'eval.py'}:{NAME}")
    config.checkpoint, config.data_root, config.workdir = str(world / "model"), str(world / data), str(world / "runs")
    config.image_size, config.batch_size, config.top_k, config.ks = SIZE, 4, 6, (1, 5)
    config.projection.file = str(world / "projection.safetensors")
    check_config(config)
    return run(config)[NAME]


def _refused(world: Path, data: str = "data") -> str:
    """The line eval.py prints for the refusal (eval_command.main)."""
    with pytest.raises((ValueError, OSError)) as refusal:
        _run(world, data)
    line = f"error: {refusal.value}"
    assert "\n" not in line
    return line


def _changed(world: Path, names: str, store: str = "database") -> str:
    path = world / "runs" / f"{NAME}_{store}.npy"
    return (f"error: config: {path} was described earlier with other inputs or settings: {names} (recorded in "
            f"{path}.progress.json); set them back, {REMEDY}")


class _Kept:
    """Files put back as they were, bytes and modification time, after a case changed them."""

    def __init__(self, *paths: Path):
        self.saved = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in paths}

    def restore(self):
        for path, (data, mtime) in self.saved.items():
            path.write_bytes(data)
            os.utime(path, ns=(mtime, mtime))


def test_a_rerun_after_any_change_is_refused_naming_it_and_resumes_once_all_is_back(world, fixtures_dir):
    expected = _run(world)
    assert json.loads((world / "runs" / "results.json").read_text())[NAME] == expected
    assert expected["descriptor_dim"] == 8 and expected["resumed_items"] == 0

    folder = world / "data" / "msls" / "train_val" / "cph" / "database"
    image = sorted((folder / "images").iterdir())[3]
    kept = _Kept(image)
    cv2.imwrite(str(image), 255 - cv2.imread(str(image)))  # other contents under the same name
    assert _refused(world) == _changed(world, "image_files_sha256")
    kept.restore()

    tables = [folder / f"{name}.csv" for name in ("seq_info", "postprocessed", "raw", "subtask_index")]
    kept = _Kept(*tables)
    for table in tables:  # the same rows, in the reverse order, in every table of the folder
        header, *rows = table.read_text().splitlines()
        table.write_text("\n".join([header, *rows[::-1]]) + "\n")
    assert _refused(world) == _changed(world, "image_files_sha256, item_list_sha256, items")
    kept.restore()

    assert _refused(world, "other_data") == _changed(world, "data_root, image_files_sha256, item_list_sha256")

    shutil.move(world / "model", world / "model_kept")
    tensors = load_file(str(fixtures_dir / "unipr3d_tiny.safetensors"))
    key = next(k for k in sorted(tensors) if "salad" in k and tensors[k].dtype == np.float32)
    tensors[key] = tensors[key] + np.float32(1e-3)  # another model, converted to the same path
    save_file(tensors, str(world / "other.safetensors"))
    assert convert_main([str(world / "other.safetensors"), str(world / "model"), "--dino-num-heads", "4"]) == 0
    assert _refused(world) == _changed(world, "model_weights_sha256")
    shutil.rmtree(world / "model")
    shutil.move(world / "model_kept", world / "model")

    projection = world / "projection.safetensors"
    kept = _Kept(projection)
    _projection(projection, seed=1)
    assert _refused(world) == _changed(world, "projection_file_sha256")
    _projection(projection, seed=0, nan_in_mean=True)
    assert _refused(world) == f"error: {projection}: not a usable projection: its mean hold 1 NaN or infinite values"
    kept.restore()

    queries, database = (world / "runs" / f"{NAME}_{name}.npy" for name in ("queries", "database"))
    kept = _Kept(queries, database, database.with_name(database.name + ".progress.json"))
    with open(queries, "r+b") as f:  # cut short
        f.truncate(queries.stat().st_size - 100)
    size = queries.stat().st_size
    database_refusal = _refused(world)  # the database pass is proved first, then the query pass
    assert database_refusal == (f"error: {queries}: {size} bytes where its header declares a ({expected['num_queries']}, "
                                f"8) float32 store of {size + 100} bytes (the file was cut short, extended or "
                                f"replaced); {queries}.progress.json cannot be resumed from: {REMEDY}")
    kept.restore()
    store = np.load(database, mmap_mode="r+")
    store[-1] = 0  # a row its record counts but the run never wrote (a record ahead of its store)
    store.flush()
    del store
    assert _refused(world) == (f"error: {database}: its first {expected['num_database']} rows are not those "
                               f"{database}.progress.json recorded (the store was changed, or the record is ahead "
                               f"of it); {REMEDY}")
    kept.restore()
    record = database.with_name(database.name + ".progress.json")
    record.write_text(record.read_text()[:40])  # damaged
    assert _refused(world).startswith(f"error: {record}: not a readable progress record (JSONDecodeError: ")
    kept.restore()

    got = _run(world)
    assert got["described_items"] == 0 and got["resumed_items"] == expected["num_database"] + expected["num_queries"]
    assert {k: v for k, v in got.items() if k.startswith("R@")} == {
        k: v for k, v in expected.items() if k.startswith("R@")}
