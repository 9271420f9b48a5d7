"""eval.py killed part way (SIGKILL from outside, in the database pass and in the query pass of a generated MSLS
world with sequences) and run again: it continues from its records, describes fewer items, and gives exactly the
results of a run never killed (same program, same machine); changed settings are refused naming them."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jax_processes import jax_process_env
from unipr3d_jax.convert import main as convert_main
from unipr3d_jax.data.synthetic import write_msls

REPO = Path(__file__).parent.parent
SIZE = (70, 112)
NAME = "msls_val_seq"
ONE_DEVICE = jax_process_env()  # batches of 1: many batches per pass


@pytest.fixture(scope="module")
def setup(tmp_path_factory, fixtures_dir):
    root = tmp_path_factory.mktemp("eval_resume")
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(root / "model"),
                         "--dino-num-heads", "4"]) == 0
    write_msls(root / "data" / "msls", cities=("cph", "sf"), frames=16, spacing=6.0, sequence_length=16,
               size_hw=SIZE)
    return root


def _command(setup, workdir, *changes):
    return [sys.executable, str(REPO / "eval.py"), "--config", f"{REPO / 'configs' / 'eval.py'}:{NAME}",
            f"--config.checkpoint={setup / 'model'}", f"--config.data_root={setup / 'data'}",
            f"--config.workdir={workdir}", f"--config.image_size={SIZE}", "--config.batch_size=1",
            "--config.top_k=6", "--config.ks=(1, 5)", *changes]


def _done(workdir, name: str) -> int:
    record = workdir / f"{NAME}_{name}.npy.progress.json"
    try:
        return json.loads(record.read_text())["done"]
    except (OSError, ValueError):  # not written yet
        return 0


def _kill_when(setup, workdir, name: str, done: int) -> int:
    """Starts eval.py, SIGKILLs it once pass `name` has recorded `done` items; returns what that pass held."""
    run = subprocess.Popen(_command(setup, workdir), env=ONE_DEVICE, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while _done(workdir, name) < done and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    run.send_signal(signal.SIGKILL)
    assert run.wait() == -signal.SIGKILL, "the evaluation finished before it could be killed"
    return _done(workdir, name)


def _results(workdir):
    return json.loads((workdir / "results.json").read_text())[NAME]


@pytest.mark.slow
def test_a_killed_evaluation_resumes_to_the_same_results_and_refuses_other_settings(setup, tmp_path):
    straight = subprocess.run(_command(setup, tmp_path / "straight"), env=ONE_DEVICE, capture_output=True, text=True)
    assert straight.returncode == 0, straight.stderr[-3000:]
    expected = _results(tmp_path / "straight")
    total = expected["num_database"] + expected["num_queries"]
    assert expected["resumed_items"] == 0 and expected["described_items"] == total

    killed = tmp_path / "killed"
    database_kept = _kill_when(setup, killed, "database", 3)
    assert 3 <= database_kept < expected["num_database"]
    queries_kept = _kill_when(setup, killed, "queries", 2)  # the database pass resumed, then the query pass killed
    assert _done(killed, "database") == expected["num_database"] and 2 <= queries_kept < expected["num_queries"]
    resumed = subprocess.run(_command(setup, killed), env=ONE_DEVICE, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    got = _results(killed)
    assert got["resumed_items"] == expected["num_database"] + queries_kept
    assert got["described_items"] == expected["num_queries"] - queries_kept
    assert {k: v for k, v in got.items() if k.startswith("R@")} == {
        k: v for k, v in expected.items() if k.startswith("R@")}
    for name in ("database", "queries"):
        np.testing.assert_array_equal(np.load(killed / f"{NAME}_{name}.npy"),
                                      np.load(tmp_path / "straight" / f"{NAME}_{name}.npy"))
    with np.load(killed / f"{NAME}_predictions.npz") as a, np.load(tmp_path / "straight" / f"{NAME}_predictions.npz") as b:
        np.testing.assert_array_equal(a["predictions"], b["predictions"])
        np.testing.assert_array_equal(a["distances"], b["distances"])

    finished_again = subprocess.run(_command(setup, killed), env=ONE_DEVICE, capture_output=True, text=True)
    assert finished_again.returncode == 0 and _results(killed)["described_items"] == 0  # nothing described again

    other = subprocess.run(_command(setup, killed, "--config.image_size=(56, 84)", "--config.stored_lora=ignore"),
                           env=ONE_DEVICE, capture_output=True, text=True)
    assert other.returncode == 2
    assert other.stderr.strip().splitlines()[-1] == (
        f"error: config: {killed / (NAME + '_database.npy')} was described earlier with other inputs or settings: "
        f"image_size, model_weights_sha256, stored_lora (recorded in {killed / (NAME + '_database.npy.progress.json')}); set them back, choose another "
        "workdir, or pass --config.resume=False to describe again")
    again = subprocess.run(_command(setup, killed, "--config.resume=False"), env=ONE_DEVICE, capture_output=True,
                           text=True)
    assert again.returncode == 0 and _results(killed)["described_items"] == total


@pytest.mark.slow
def test_an_evaluation_in_a_bucket_killed_in_its_database_pass_resumes_to_the_same_recall(setup, gcs, tmp_path):
    from unipr3d_jax.locations import location

    bucket = location(gcs.make_bucket("evaluations"))
    env = jax_process_env()  # with the server's endpoint
    straight = subprocess.run(_command(setup, tmp_path / "straight"), env=env, capture_output=True, text=True)
    assert straight.returncode == 0, straight.stderr[-3000:]
    expected = _results(tmp_path / "straight")

    workdir = bucket / "eval"
    run = subprocess.Popen(_command(setup, workdir), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           cwd=tmp_path)
    deadline = time.monotonic() + 300
    while _done(workdir, "database") < 3 and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    run.send_signal(signal.SIGKILL)
    assert run.wait() == -signal.SIGKILL, "the evaluation finished before it could be killed"
    kept = _done(workdir, "database")
    assert 3 <= kept < expected["num_database"]
    chunks = sorted((workdir / f"{NAME}_database.npy.chunks").iterdir())
    first = chunks[0].read_bytes()
    chunks[0].write_bytes(first[:-4] + bytes(4))  # an object replaced under the resumed pass: refused
    refused = subprocess.run(_command(setup, workdir), env=env, capture_output=True, text=True, cwd=tmp_path)
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines()[-1].startswith(
        f"error: {workdir}/{NAME}_database.npy: its first {kept} rows are not those {workdir}/{NAME}_database.npy"
        ".progress.json recorded")
    chunks[0].write_bytes(first)
    resumed = subprocess.run(_command(setup, workdir), env=env, capture_output=True, text=True, cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    got = json.loads((workdir / "results.json").read_text())[NAME]
    assert got["resumed_items"] == kept and got["described_items"] == expected["described_items"] - kept
    assert {k: v for k, v in got.items() if k.startswith("R@")} == {
        k: v for k, v in expected.items() if k.startswith("R@")}
    with (workdir / f"{NAME}_predictions.npz").open("rb") as f, np.load(f) as a, \
            np.load(tmp_path / "straight" / f"{NAME}_predictions.npz") as b:
        np.testing.assert_array_equal(a["predictions"], b["predictions"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["straight"]  # no local "gs:" folder
