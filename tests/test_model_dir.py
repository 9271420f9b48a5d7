"""The model directory: versioned, backward compatible, refused clearly when it is not one this code reads."""

import json
import shutil
import threading
import time

import jax
import numpy as np
import pytest
from flax import traverse_util
from numerics import FLOAT32_ATOL

from unipr3d_jax import load_unipr3d
from unipr3d_jax.weights import model_dir
from unipr3d_jax.weights.model_dir import (
    CONFIG_FILE,
    FORMAT_VERSION,
    PROVENANCE_FILE,
    ModelDirError,
    config_from_json,
    write_model_dir,
)


def test_a_directory_written_before_versioning_gives_the_same_descriptors(fixtures_dir):
    # Written by the converter of commit e2fb01b (no format_version, conversion_report.json): see fixtures/README.md.
    legacy = fixtures_dir / "model_dir_v0"
    model, variables = load_unipr3d(legacy / "unipr3d_tiny")
    expected = np.load(legacy / "descriptors.npz")
    got = np.asarray(jax.jit(model.apply)(variables, expected["images"]))  # one compilation, not one per operation
    np.testing.assert_allclose(got, expected["descriptors"], rtol=0, atol=FLOAT32_ATOL)  # computed on another CPU


def test_written_directories_carry_the_version_and_round_trip(tmp_path, fixtures_dir):
    # In the stacked layout, unlike the fixture's.
    model, variables = load_unipr3d(fixtures_dir / "model_dir_v0" / "unipr3d_tiny", scan_layers=True)
    config, variables = model.config, jax.device_get(variables)
    target = write_model_dir(tmp_path / "model", config, variables, {"trained_by": "test"})
    stored = json.loads((target / CONFIG_FILE).read_text())
    assert stored["format_version"] == FORMAT_VERSION and stored["model"] == "unipr3d"
    assert json.loads((target / PROVENANCE_FILE).read_text()) == {"trained_by": "test"}
    model, loaded = load_unipr3d(target)
    assert model.config == config
    for path, value in traverse_util.flatten_dict(variables).items():
        np.testing.assert_array_equal(traverse_util.flatten_dict(loaded)[path], value, err_msg="/".join(path))


class _FailingWithAWriteInFlight:
    """A checkpointer whose save fails while one of its writes is still on its way: it lands, parent folders and
    all, just after the failed write's staging folder was first removed."""

    def save(self, directory, variables):
        staging = directory.parent

        def late_write():
            while staging.exists():
                time.sleep(0.001)
            (directory / "ocdbt.process_0" / "d").mkdir(parents=True)
            (directory / "ocdbt.process_0" / "d" / "late").write_bytes(b"late")

        self.writer = threading.Thread(target=late_write)
        self.writer.start()
        raise ValueError("RESOURCE_EXHAUSTED: no space left on the device")

    def wait_until_finished(self):
        pass


def test_a_failed_write_leaves_nothing_behind_also_of_writes_that_land_after_it_failed(tmp_path, fixtures_dir,
                                                                                       monkeypatch):
    model, variables = load_unipr3d(fixtures_dir / "model_dir_v0" / "unipr3d_tiny")
    checkpointer = _FailingWithAWriteInFlight()
    monkeypatch.setattr(model_dir, "this_process_checkpointer", lambda: checkpointer)
    with pytest.raises(OSError, match=r"model: not written \(RESOURCE_EXHAUSTED: no space left on the device\); "
                                      "nothing of it was left behind"):
        write_model_dir(tmp_path / "model", model.config, variables, {})
    checkpointer.writer.join()
    assert [p.relative_to(tmp_path) for p in tmp_path.rglob("*")] == []


def test_a_newer_version_is_refused_naming_the_file(tmp_path, fixtures_dir):
    target = tmp_path / "newer"
    shutil.copytree(fixtures_dir / "model_dir_v0" / "unipr3d_tiny", target)
    values = json.loads((target / CONFIG_FILE).read_text())
    (target / CONFIG_FILE).write_text(json.dumps({**values, "format_version": FORMAT_VERSION + 1}))
    with pytest.raises(ModelDirError, match=rf"{target / CONFIG_FILE}: format_version {FORMAT_VERSION + 1}"):
        load_unipr3d(target)


@pytest.mark.parametrize("text, problem", [("{", "not a readable model config"),
                                           ('{"model": "resnet"}', "'model' must be one of"),
                                           ('{"model": "unipr3d", "backbone": {}}', "keys backbone and heads")])
def test_a_damaged_config_is_refused_naming_the_file(tmp_path, text, problem):
    path = tmp_path / CONFIG_FILE
    path.write_text(text)
    with pytest.raises(ModelDirError, match=problem) as error:
        config_from_json(path)
    assert str(path) in str(error.value)


def test_an_edited_config_whose_sizes_cannot_be_is_refused_naming_the_file(tmp_path, fixtures_dir):
    target = tmp_path / "edited"
    shutil.copytree(fixtures_dir / "model_dir_v0" / "unipr3d_tiny", target)
    values = json.loads((target / CONFIG_FILE).read_text())
    values["backbone"]["embed_dim"] = 50  # not divisible by the 3 heads
    (target / CONFIG_FILE).write_text(json.dumps(values))
    with pytest.raises(ModelDirError, match=rf"^{target / CONFIG_FILE}: BackboneConfig.embed_dim=50 is not divisible"):
        load_unipr3d(target)
