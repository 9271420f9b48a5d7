"""eval.py on two JAX processes (one CPU device each, connected through jax.distributed and gloo) gives the same
descriptors (within float32 rounding: the programs differ), neighbours (up to ties) and recall as one process with two
devices: on sequences of 5, so the frame cache runs with each process loading its share of every chunk. Each process
keeps and searches only the database rows it described, and resumes its own part."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fakes.network import free_port
from jax_processes import jax_process_env
from numerics import FLOAT32_ATOL, assert_same_neighbours
from unipr3d_jax.convert import main as convert_main
from unipr3d_jax.data.msls import VAL_CITIES, msls_places
from unipr3d_jax.data.synthetic import write_msls
from unipr3d_jax.retrieval import brute_force_search, recall_at_k
from unipr3d_jax.retrieval.approximate import ApproximateIndex
from unipr3d_jax.retrieval.projection import fit_projection, load_projection, moments_of
from unipr3d_jax.retrieval.sharded import owned_items

pytestmark = pytest.mark.slow

REPO = Path(__file__).parent.parent
SIZE = (42, 56)


def _eval(checkpoint: Path, data: Path, workdir: Path, *extra: str) -> list[str]:
    return [sys.executable, "eval.py", "--config", "configs/eval.py:msls_val_seq", f"--config.checkpoint={checkpoint}",
            f"--config.data_root={data}", f"--config.workdir={workdir}", f"--config.image_size={SIZE}",
            "--config.batch_size=3", "--config.top_k=6", "--config.ks=(1, 5)", *extra]


def test_two_processes_equal_one_process_with_two_devices(tmp_path, fixtures_dir):
    checkpoint = tmp_path / "model"
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(checkpoint), "--dino-num-heads", "4"]) == 0
    write_msls(tmp_path / "data" / "msls", cities=("cph", "sf"), frames=10, spacing=6.0, sequence_length=10,
               size_hw=SIZE)
    one_device_each = jax_process_env(1, JAX_CPU_COLLECTIVES_IMPLEMENTATION="gloo")
    address = f"localhost:{free_port()}"
    hosts = [subprocess.Popen(_eval(checkpoint, tmp_path / "data", tmp_path / "two_processes",
                                    "--config.distributed.enabled=True",
                                    f"--config.distributed.coordinator_address={address}",
                                    "--config.distributed.num_processes=2", f"--config.distributed.process_id={i}"),
                              cwd=REPO, env=one_device_each, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    two_devices = jax_process_env(2)
    single = subprocess.run(_eval(checkpoint, tmp_path / "data", tmp_path / "one_process"), cwd=REPO, env=two_devices,
                            capture_output=True, text=True, timeout=600, check=False)
    outputs = [h.communicate(timeout=600) for h in hosts]
    for host, (_, err) in zip(hosts, outputs):
        assert host.returncode == 0, "\n\n".join(e[-2500:] for _, e in outputs)
    assert single.returncode == 0, single.stderr[-3000:]
    assert "msls_val_seq" in outputs[0][0] and "R@1" not in outputs[1][0]  # process 0 alone reports

    results = [json.loads((tmp_path / name / "results.json").read_text())["msls_val_seq"]
               for name in ("two_processes", "one_process")]
    for key in ("num_queries", "num_database", "dino_frames"):
        assert results[0][key] == results[1][key], key
    assert results[0]["dino_frames"] < 5 * (results[0]["num_queries"] + results[0]["num_database"])
    saved = [np.load(tmp_path / name / "msls_val_seq_predictions.npz") for name in ("two_processes", "one_process")]
    assert_same_neighbours(*[(s["distances"], s["predictions"]) for s in saved])
    positives = msls_places(tmp_path / "data" / "msls", VAL_CITIES, length=5).positives
    for result, s in zip(results, saved):
        assert [result[f"R@{k}"] for k in (1, 5)] == [100 * recall_at_k(s["predictions"], positives, (1, 5))[k]
                                                      for k in (1, 5)]
    # Batches of 4 (3 rounded up to the two devices): process i described and kept rows 2i, 2i + 1 of each.
    workdir, count = tmp_path / "two_processes", results[0]["num_database"]
    assert not (workdir / "msls_val_seq_database.npy").exists()
    parts = [workdir / f"msls_val_seq_database.process-{i}-of-2.npy" for i in range(2)]
    kept = [owned_items(count, 4, slice(2 * i, 2 * i + 2)) for i in range(2)]
    shards = [np.load(part) for part in parts]
    assert [len(s) for s in shards] == [len(k) for k in kept] and sum(map(len, kept)) == count
    assert all(len(k) < count for k in kept)  # neither process holds the whole database
    whole = np.load(tmp_path / "one_process" / "msls_val_seq_database.npy")
    for rows, items in zip(shards, kept):
        np.testing.assert_allclose(rows, whole[items], rtol=0, atol=FLOAT32_ATOL)
    assert not (workdir / "results.json.partial").exists()

    # As if killed while process 1 had recorded one database batch and process 0 all: both resume from the least.
    record = parts[1].with_name(parts[1].name + ".progress.json")
    assert json.loads(record.read_text())["done"] == count
    written = np.ascontiguousarray(shards[1][:2])  # its rows of the first batch (items 2 and 3)
    record.write_text(json.dumps(dict(json.loads(record.read_text()), done=4, rows=2,
                                      rows_sha256=hashlib.sha256(written.tobytes()).hexdigest())))
    store = np.load(parts[1], mmap_mode="r+")
    store[2:] = 0  # what the killed run had not written
    store.flush()
    del store
    address = f"localhost:{free_port()}"
    hosts = [subprocess.Popen(_eval(checkpoint, tmp_path / "data", workdir, "--config.distributed.enabled=True",
                                    f"--config.distributed.coordinator_address={address}",
                                    "--config.distributed.num_processes=2", f"--config.distributed.process_id={i}"),
                              cwd=REPO, env=one_device_each, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    outputs = [h.communicate(timeout=600) for h in hosts]
    assert all(h.returncode == 0 for h in hosts), "\n\n".join(e[-2500:] for _, e in outputs)
    resumed = json.loads((workdir / "results.json").read_text())["msls_val_seq"]
    assert resumed["resumed_items"] == 4 + results[0]["num_queries"]
    assert resumed["described_items"] == count - 4
    for part, rows in zip(parts, shards):
        np.testing.assert_array_equal(np.load(part), rows)  # the same program
    with np.load(workdir / "msls_val_seq_predictions.npz") as again:
        np.testing.assert_array_equal(again["predictions"], saved[0]["predictions"])

    # The same command on one process with one device: batches of 3 (not rounded up to 4), a setting derived from
    # the devices, so the whole query store resumes; the database, kept in parts by two processes, is described.
    alone = subprocess.run(_eval(checkpoint, tmp_path / "data", workdir), cwd=REPO, env=jax_process_env(1),
                           capture_output=True, text=True, timeout=600, check=False)
    assert alone.returncode == 0, alone.stderr[-3000:]
    rerun = json.loads((workdir / "results.json").read_text())["msls_val_seq"]
    assert rerun["resumed_items"] == results[0]["num_queries"] and rerun["described_items"] == count
    assert [rerun[f"R@{k}"] for k in (1, 5)] == [results[0][f"R@{k}"] for k in (1, 5)]
    record = workdir / "msls_val_seq_queries.npy.progress.json"
    assert json.loads(record.read_text())["derived"] == {"rounded_batch_size": 4}  # as the two processes wrote it
    (workdir / "msls_val_seq_database.npy").unlink()
    (workdir / "msls_val_seq_database.npy.progress.json").unlink()
    # Search-time settings reuse the stores: PCA fitted on the whole database (the processes' moments combined), an
    # IVF-Flat index over each process's projected rows (every cell visited, so exact), the lists merged.
    address = f"localhost:{free_port()}"
    hosts = [subprocess.Popen(_eval(checkpoint, tmp_path / "data", workdir, "--config.distributed.enabled=True",
                                    f"--config.distributed.coordinator_address={address}",
                                    "--config.distributed.num_processes=2", f"--config.distributed.process_id={i}",
                                    "--config.projection.dim=4", "--config.index.kind=ivf_flat",
                                    "--config.index.nlist=2", "--config.index.nprobe=2"),
                              cwd=REPO, env=one_device_each, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    outputs = [h.communicate(timeout=600) for h in hosts]
    assert all(h.returncode == 0 for h in hosts), "\n\n".join(e[-2500:] for _, e in outputs)
    compact = json.loads((workdir / "results.json").read_text())["msls_val_seq"]
    assert compact["described_items"] == 0 and compact["descriptor_dim"] == 4
    assert compact["projection_samples"] == count
    projection = load_projection(workdir / "msls_val_seq_projection.safetensors")
    full = np.zeros((count, shards[0].shape[1]), np.float32)
    for rows, items in zip(shards, kept):
        full[items] = rows
    whole_fit = fit_projection(moments_of(full), 4)
    np.testing.assert_allclose(projection.components, whole_fit.components, rtol=0, atol=1e-5)
    np.testing.assert_allclose(projection.variances, whole_fit.variances, rtol=1e-5)
    for i, items in enumerate(kept):
        assert ApproximateIndex.load(workdir / f"msls_val_seq_index.process-{i}-of-2.safetensors").rows == len(items)
    database = np.zeros((count, 4), np.float32)
    for rows, items in zip(shards, kept):
        database[items] = projection(rows)
    with np.load(workdir / "msls_val_seq_predictions.npz") as found:
        assert_same_neighbours((found["distances"], found["predictions"]),
                               brute_force_search(projection(np.load(workdir / "msls_val_seq_queries.npy")), database,
                                                  found["predictions"].shape[1]), rtol=1e-5)
