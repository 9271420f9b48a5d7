"""The place index on two JAX processes (one CPU device each, jax.distributed over gloo): each process keeps the
descriptors it described as its own part of the index, a killed build resumes from what both recorded, appends
grow each part, and a query on two processes (each searching its part, the lists merged) or on one lists what one
process with two devices lists for the index it built alone."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fakes.network import free_port
from jax_processes import jax_process_env
from unipr3d_jax.convert import main as convert_main
from unipr3d_jax.data.synthetic import CONDITIONS, Street, render
from unipr3d_jax.place_index.storage import read_index, read_parts
from unipr3d_jax.retrieval.sharded import owned_items

pytestmark = pytest.mark.slow

SIZE = "70x112"
ONE_DEVICE_EACH = jax_process_env(1, JAX_CPU_COLLECTIVES_IMPLEMENTATION="gloo")
TWO_DEVICES = jax_process_env(2)
COMPACT = ["--projection-dim", "4", "--index-kind", "ivf_flat", "--nlist", "2"]


def _command(action: str, images: Path, index: Path, checkpoint: Path, *extra: str) -> list[str]:
    model = ["--checkpoint", str(checkpoint), "--image-size", SIZE] if action == "build" else ["--top-k", "3"]
    return [sys.executable, "-m", "unipr3d_jax.place_index", action, "--images", str(images), "--index", str(index),
            "--batch-size", "2", *model, *extra]


def _two_processes(command: list[str]) -> list[subprocess.Popen]:
    address = f"localhost:{free_port()}"
    return [subprocess.Popen([*command, "--num-processes", "2", "--process-id", str(i), "--coordinator-address",
                              address], env=ONE_DEVICE_EACH, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for i in range(2)]


def _finished(hosts: list[subprocess.Popen]) -> str:
    outputs = [h.communicate(timeout=600) for h in hosts]
    assert all(h.returncode == 0 for h in hosts), "\n\n".join(err[-2500:] for _, err in outputs)
    assert " items (" not in outputs[1][0] and not _listed(outputs[1][0])  # process 0 alone reports
    return outputs[0][0]


def _one_process(command: list[str]) -> str:
    done = subprocess.run(command, env=TWO_DEVICES, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def _record(index: Path, process: int) -> int:
    try:
        return json.loads((index / f"pending.process-{process}-of-2.npy.progress.json").read_text())["done"]
    except (OSError, ValueError):  # not written yet
        return 0


def _listed(output: str) -> list[tuple[str, float]]:
    """(entry, distance) of every match a query printed."""
    return [(line.split()[1], float(line.split()[3])) for line in output.splitlines() if line.startswith("  ")]


def test_two_processes_keep_their_own_parts_resume_a_killed_build_and_search_as_one(tmp_path, fixtures_dir):
    import cv2

    checkpoint = tmp_path / "model"
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(checkpoint), "--dino-num-heads", "4"]) == 0
    street = Street.random(300, 3)
    for folder, xs in (("walk", range(0, 48, 2)), ("more", range(48, 60, 2)), ("new", (5.5, 31.5))):
        (tmp_path / folder).mkdir()
        for i, x in enumerate(xs):
            cv2.imwrite(str(tmp_path / folder / f"{folder}_{i:03d}.jpg"),
                        render(street, x, CONDITIONS["day"], (70, 112))[..., ::-1])
    one, two = tmp_path / "one", tmp_path / "two"
    _one_process(_command("build", tmp_path / "walk", one, checkpoint, *COMPACT))

    hosts = _two_processes(_command("build", tmp_path / "walk", two, checkpoint, *COMPACT))
    while min(_record(two, 0), _record(two, 1)) < 6 and all(h.poll() is None for h in hosts):
        time.sleep(0.005)
    for host in hosts:
        host.kill()
    assert [h.wait() for h in hosts] == [-signal.SIGKILL] * 2, "the build finished before it could be killed"
    kept = min(_record(two, 0), _record(two, 1))
    assert 6 <= kept < 24 and not (two / "index.json").exists()
    out = _finished(_two_processes(_command("build", tmp_path / "walk", two, checkpoint, *COMPACT)))
    assert f"{two}: 24 items (24 added, {kept} of them described by an interrupted build), descriptors (24, 4) in 2 " \
           "parts, ivf_flat index" in out
    assert not list(two.glob("pending*"))

    # Batches of 2, one row on each process: process i described and keeps items i, i + 2, ...
    meta, parts = read_parts(two)
    for i, part in enumerate(parts):
        np.testing.assert_array_equal(part.items, owned_items(24, 2, slice(i, i + 1)))
        assert part.descriptors.shape == (12, 4)
        assert part.approximate.name == f"approximate-0.process-{i}-of-2.safetensors"
    whole = read_index(one)[1]
    np.testing.assert_allclose(read_index(two)[1], whole, rtol=0, atol=1e-4)  # PCA fits of float32 sums

    _one_process(_command("build", tmp_path / "more", one, checkpoint))
    out = _finished(_two_processes(_command("build", tmp_path / "more", two, checkpoint)))
    assert f"{two}: 30 items (6 added), descriptors (30, 4) in 2 parts, ivf_flat index" in out
    meta, parts = read_parts(two)
    assert [len(p.items) for p in parts] == [15, 15] and sorted(p.name for p in two.glob("*.npy")) == [
        f"{kind}-1.process-{i}-of-2.npy" for kind in ("descriptors", "items") for i in range(2)]
    np.testing.assert_allclose(read_index(two)[1], read_index(one)[1], rtol=0, atol=1e-4)

    expected = _listed(_one_process(_command("query", tmp_path / "new", one, checkpoint, "--nprobe", "2")))
    for found in (_finished(_two_processes(_command("query", tmp_path / "new", two, checkpoint, "--nprobe", "2"))),
                  _one_process(_command("query", tmp_path / "new", two, checkpoint, "--nprobe", "2"))):
        found = _listed(found)
        assert [entry for entry, _ in found] == [entry for entry, _ in expected] and len(found) == 6
        np.testing.assert_allclose([d for _, d in found], [d for _, d in expected], rtol=0, atol=2e-4)
