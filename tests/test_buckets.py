"""Locations in a bucket (unipr3d_jax.locations, the folder lock) against a real Cloud Storage server."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from unipr3d_jax.folder_lock import FolderInUse, FolderLock
from unipr3d_jax.locations import LocationError, absolute, atomic_write, is_bucket, location


def test_local_paths_stay_paths_and_bucket_urls_become_epaths(tmp_path, gcs):
    assert location(tmp_path / "a") == tmp_path / "a" and isinstance(location(str(tmp_path)), Path)
    assert location("relative/dir") == Path("relative/dir")
    bucket = location(gcs.make_bucket("some-bucket") + "/run")
    assert is_bucket(bucket) and os.fspath(bucket / "x.json") == "gs://some-bucket/run/x.json"
    assert location(bucket) is bucket and absolute(bucket) is bucket
    assert not is_bucket(tmp_path) and not is_bucket("gs://some-bucket/run")


@pytest.mark.parametrize("url", ["s4://bucket/run", "gcs://bucket/run", "gs:/bucket/run", "ftp://host/x"])
def test_a_scheme_nothing_handles_is_refused_naming_it(url):
    with pytest.raises(LocationError, match=f"--index: {url}: no storage here handles {url.split(':')[0]}:"):
        location(url, "--index")


def test_a_bucket_that_does_not_exist_is_refused_naming_the_url(gcs):
    with pytest.raises(LocationError, match="--index: gs://no-such-bucket/index: the bucket no-such-bucket does not "
                                            "exist"):
        location("gs://no-such-bucket/index", "--index")


def test_a_bucket_url_without_credentials_is_refused_at_once(tmp_path):
    script = ("from unipr3d_jax.locations import location\n"
              "try:\n    location('gs://runs/seq5', 'config.workdir')\n"
              "except ValueError as error:\n    print(error)\n")
    env = {k: v for k, v in os.environ.items() if k != "STORAGE_EMULATOR_HOST"}
    refused = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                             env=dict(env, GOOGLE_APPLICATION_CREDENTIALS=str(tmp_path / "missing.json")))
    assert refused.stdout.startswith("config.workdir: gs://runs/seq5: no Google Cloud credentials (File "
                                     f"{tmp_path / 'missing.json'} was not found"), refused.stdout + refused.stderr


def test_an_atomic_write_to_a_bucket_replaces_the_object_whole(gcs):
    folder = location(gcs.make_bucket("atomic")) / "sub"
    atomic_write(folder / "index.json", lambda f: f.write(b'{"generation": 0}'))
    atomic_write(folder / "index.json", lambda f: f.write(b'{"generation": 1}'))
    assert json.loads((folder / "index.json").read_text()) == {"generation": 1}
    assert [p.name for p in folder.iterdir()] == ["index.json"]


def test_a_failed_write_to_a_bucket_leaves_the_old_object(gcs):
    target = location(gcs.make_bucket("failed-write")) / "index.json"
    atomic_write(target, lambda f: f.write(b"old"))

    def fail_part_way(f):
        f.write(b"new, half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        atomic_write(target, fail_part_way)
    assert target.read_bytes() == b"old"


def test_a_bucket_folder_has_one_lock_holder_and_names_it(gcs):
    folder = location(gcs.make_bucket("locks")) / "index"
    first = FolderLock(folder, "build.lock", "a running place index build", "wait for it")
    first.acquire()
    holder = json.loads((folder / "build.lock").read_text())
    assert holder["pid"] == os.getpid()
    with pytest.raises(FolderInUse, match=rf"{folder} is in use by a running place index build \(pid {os.getpid()} "
                                          rf"on .* since .*\); wait for it; if that process is gone, delete "
                                          rf"{folder}/build.lock"):
        FolderLock(folder, "build.lock", "a running place index build", "wait for it").acquire()
    first.release()
    assert not (folder / "build.lock").exists()
    with FolderLock(folder, "build.lock", "a running place index build", "wait for it"):
        pass


def test_a_lock_left_by_a_killed_process_of_this_host_is_taken_over(gcs, tmp_path):
    folder = location(gcs.make_bucket("stale-locks")) / "run"
    killed = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(killed.stdout)
    (folder / "train.lock").write_text(json.dumps({"host": socket.gethostname(), "pid": dead_pid, "since": "then"}))
    with FolderLock(folder, "train.lock", "a running train.py", "wait"):
        assert json.loads((folder / "train.lock").read_text())["pid"] == os.getpid()
    (folder / "train.lock").write_text(json.dumps({"host": "another-vm", "pid": dead_pid, "since": "then"}))
    with pytest.raises(FolderInUse, match=f"pid {dead_pid} on another-vm since then"):
        FolderLock(folder, "train.lock", "a running train.py", "wait").acquire()


def test_convert_writes_a_model_folder_into_a_bucket_that_loads_back_bit_for_bit(gcs, fixtures_dir, tmp_path,
                                                                                  capsys):
    import jax
    import numpy as np

    from unipr3d_jax import load_unipr3d
    from unipr3d_jax.convert import main as convert_main
    from unipr3d_jax.weights.model_dir import ModelDirError

    bucket = gcs.make_bucket("models")
    for dst in (f"{bucket}/tiny", str(tmp_path / "tiny")):
        assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), dst, "--dino-num-heads", "4"]) == 0
    folder = location(f"{bucket}/tiny")
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "files.json", "provenance.json", "variables"]
    (_, in_bucket), (_, local) = load_unipr3d(f"{bucket}/tiny"), load_unipr3d(tmp_path / "tiny")
    assert jax.tree.structure(in_bucket) == jax.tree.structure(local)
    for a, b in zip(jax.tree.leaves(in_bucket), jax.tree.leaves(local)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    capsys.readouterr()
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), f"{bucket}/tiny"]) == 1
    assert f"{bucket}/tiny: already exists" in capsys.readouterr().err
    (folder / "files.json").unlink()  # the commit object: a write stopped before it is no model folder
    with pytest.raises(ModelDirError, match=f"{folder}/files.json: missing, so the model directory in the bucket "
                                            "was not completely written"):
        load_unipr3d(f"{bucket}/tiny")
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), "s4://models/tiny"]) == 1
    assert "output: s4://models/tiny: no storage here handles s4:// locations" in capsys.readouterr().err


def test_the_planners_json_goes_to_a_bucket_whole(gcs):
    from unipr3d_jax.plan.report import check_json_destination, write_json

    target = f"{gcs.make_bucket('plans')}/runs/plan.json"
    check_json_destination(target)
    write_json(target, {"fits": True})
    assert json.loads(location(target).read_text()) == {"fits": True}
    with pytest.raises(ValueError, match="--json: s4://plans/plan.json: no storage here handles s4://"):
        check_json_destination("s4://plans/plan.json")


def test_compiled_programs_are_kept_in_a_bucket(gcs, tmp_path):
    from jax_processes import jax_process_env

    cache = f"{gcs.make_bucket('compiled')}/cache"
    script = ("import jax, jax.numpy as jnp\n"
              "from unipr3d_jax import compile_cache\n"
              f"print(compile_cache.enable({cache!r}, 'config.compile_cache'))\n"
              "print(float(jax.jit(lambda x: jnp.sin(x) * 3)(jnp.float32(2.0))))\n")
    env = jax_process_env(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_COMPILATION_CACHE_DIR="")
    ran = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert ran.returncode == 0, ran.stderr[-2000:]
    folder = location(ran.stdout.splitlines()[0])
    assert os.fspath(folder).startswith(f"{cache}/") and any(p.name.startswith("jit__lambda") for p in folder.iterdir())
    assert list(tmp_path.iterdir()) == []
