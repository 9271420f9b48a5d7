"""Training end to end on generated street worlds in the real MSLS and GSV-Cities layouts: exact resume after a
SIGKILL, the loss falling, stages, cached mining, validation, export, and configs that fail before compiling."""

import collections
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from flax import traverse_util
from jax._src.array import ArrayImpl
from safetensors.numpy import load_file, save_file

from jax_processes import jax_process_env
from unipr3d_jax import load_backbone, load_unipr3d
from unipr3d_jax.compile_cache import processor_key
from unipr3d_jax.config_files import load_config_file
from unipr3d_jax.data.synthetic import write_gsv_cities, write_msls
from unipr3d_jax.training.checkpoints import FrozenWeightsChanged, TrainCheckpoints
from unipr3d_jax.training.loop import PendingMetrics, Run, TrainingDiverged
from unipr3d_jax.training.metrics_log import read_metrics
from unipr3d_jax.training.model_init import initial_model
from unipr3d_jax.training.settings import check_config

REPO = Path(__file__).parent.parent
SIZE = (56, 70)


def _load_config(path: str, variant: str):
    return load_config_file(f"{REPO / path}:{variant}")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    write_msls(root / "msls", cities=("trondheim", "cph", "sf"), frames=40, spacing=3.0, sequence_length=20,
               size_hw=SIZE, workers=2)
    write_gsv_cities(root / "gsv", cities=("Bangkok",), places=12, size_hw=SIZE, workers=2)
    built = subprocess.run([sys.executable, "-m", "unipr3d_jax.data.build_tfds", "msls", "--manual-dir",
                            str(root / "msls"), "--data-dir", str(root / "tfds")], capture_output=True, text=True)
    assert built.returncode == 0, built.stderr[-2000:]
    return root


def _command(world, workdir, steps):
    return [sys.executable, str(REPO / "train.py"), "--config", str(REPO / "configs/seq5.py") + ":tiny",
            f"--config.data.root={world / 'msls'}", "--config.data.cities=('trondheim',)",
            f"--config.workdir={workdir}", f"--config.max_steps={steps}", "--config.checkpoint.every_steps=4",
            "--config.validation.dataset=", "--config.mesh.devices=1", "--config.model.backbone.depth=1",
            "--config.model.backbone.dino_depth=1", f"--config.compile_cache={world / 'compiled'}"]


RUN_ENV = jax_process_env()  # one device; these runs are compared only with each other


@pytest.fixture(scope="module")
def straight(world, tmp_path_factory):
    """The workdir of 8 steps never stopped, which the resumed runs must reproduce (tests only read it). It is
    the first of this module's runs to compile: the others read its programs back from the world's cache."""
    workdir = tmp_path_factory.mktemp("straight")
    run = subprocess.run(_command(world, workdir, 8), capture_output=True, text=True, env=RUN_ENV)
    assert run.returncode == 0, run.stderr[-3000:]
    return workdir


def _start(world, workdir, steps, **kwargs):
    return subprocess.Popen(_command(world, workdir, steps), env=RUN_ENV, **kwargs)


def _wait_for_checkpoint(process, directory, step):
    deadline = time.monotonic() + 300
    while not (directory / str(step)).is_dir() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)


def _variables(workdir):
    return traverse_util.flatten_dict(jax.device_get(load_unipr3d(workdir / "model")[1]))


def _largest_lora_b(state) -> float:
    flat = traverse_util.flatten_dict(jax.device_get(state.variables["lora"]))
    return max(float(np.abs(v).max()) for p, v in flat.items() if p[-1] == "lora_B")


@pytest.mark.slow
def test_resume_after_sigkill_is_exact(world, straight, tmp_path):
    killed = _start(world, tmp_path / "resumed", 8, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoints = tmp_path / "resumed" / "checkpoints"
    _wait_for_checkpoint(killed, checkpoints, 4)
    killed.send_signal(signal.SIGKILL)
    assert killed.wait() == -signal.SIGKILL, "the run finished before it could be killed"
    assert not (checkpoints / "8").exists()
    # A save cut off half-way leaves only a temporary directory, which a resume must not take for a checkpoint.
    partial = checkpoints / "6.orbax-checkpoint-tmp-1797000000"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "garbage").write_bytes(b"\x00" * 16)
    assert TrainCheckpoints(checkpoints, 4, 3).latest_step() == 4
    # A run moves with its workdir: it resumes from a copy elsewhere, the original gone.
    (tmp_path / "moved").mkdir()
    shutil.move(tmp_path / "resumed", tmp_path / "moved" / "resumed")

    resumed = subprocess.run(_command(world, tmp_path / "moved" / "resumed", 8), capture_output=True, text=True,
                             env=RUN_ENV)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "resumed from" in resumed.stderr and "at step 4" in resumed.stderr
    # The runs kept their compiled programs in the folder they were given, in this processor's subfolder.
    cache = world / "compiled"
    assert [p.name for p in cache.iterdir()] == [processor_key()] and any((cache / processor_key()).iterdir())

    expected = read_metrics(straight)
    got = read_metrics(tmp_path / "moved" / "resumed")
    assert [r["step"] for r in got] == list(range(1, 9))
    assert [r["loss"] for r in got] == [r["loss"] for r in expected]
    a, b = _variables(straight), _variables(tmp_path / "moved" / "resumed")
    assert a.keys() == b.keys()
    for path in a:
        np.testing.assert_array_equal(a[path], b[path], err_msg="/".join(path))


@pytest.mark.slow
def test_a_tfds_build_written_to_a_bucket_trains_as_the_folder_does(world, straight, gcs, tmp_path):
    from unipr3d_jax.locations import location

    data_dir = location(gcs.make_bucket("tfds-builds")) / "tfds"
    env = jax_process_env(UNIPR3D_BUCKET_CACHE=str(tmp_path / "cache"))
    build = [sys.executable, "-m", "unipr3d_jax.data.build_tfds", "msls", "--manual-dir", str(world / "msls"),
             "--data-dir", str(data_dir)]
    for said in ("built", "up to date"):
        built = subprocess.run(build, capture_output=True, text=True, env=env, cwd=tmp_path)
        assert built.returncode == 0 and f"msls: {said}" in built.stdout, built.stderr[-2000:]
    in_bucket = data_dir / "msls" / "1.0.0"
    assert (in_bucket / "dataset_info.json").is_file() and list(in_bucket.glob("msls-train.array_record-*"))
    run = subprocess.run(_command(world, tmp_path / "run", 4) + [
        "--config.data.source=tfds", f"--config.data.tfds_dir={in_bucket}"], capture_output=True, text=True,
        env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    assert [r["loss"] for r in read_metrics(tmp_path / "run")] == [r["loss"] for r in read_metrics(straight)][:4]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "run"]  # the build's copy, and no "gs:" folder
    assert any((tmp_path / "cache" / "tfds-builds" / "tfds" / "msls" / "1.0.0").glob("msls-train.array_record-*"))


def _in_process_config(world, workdir, steps):
    config = _load_config("configs/seq5.py", "tiny")
    config.model.backbone.update(depth=1, dino_depth=1)
    config.data.root = str(world / "msls")
    config.data.cities = ("trondheim",)
    config.workdir = str(workdir)
    config.mesh.devices = 1
    config.validation.dataset = ""
    config.max_steps = steps
    return config


def _host_reads_by_step(monkeypatch) -> collections.Counter:
    """How often a device array was read on the host during each step of a run (0: before the first). On CPU the
    arrays are host memory and `jax.transfer_guard` sees no transfer, so the reads are counted where float(), int(),
    bool() and jax.device_get read a jax.Array: its `_value`."""
    reads, current = collections.Counter(), [0]
    value, add = ArrayImpl._value, PendingMetrics.add
    monkeypatch.setattr(ArrayImpl, "_value", property(lambda self: (reads.update([current[0]]), value.fget(self))[1]))
    monkeypatch.setattr(PendingMetrics, "add", lambda self, step, metrics: (
        current.__setitem__(0, step), add(self, step, metrics))[1])
    return reads


@pytest.mark.slow
def test_the_steady_loop_reads_nothing_from_the_devices_outside_its_sync_steps(world, tmp_path, monkeypatch):
    config = _in_process_config(world, tmp_path / "run", 8)
    config.log_every_steps, config.checkpoint.every_steps = 3, 5
    flushed, flush = [], PendingMetrics.flush
    monkeypatch.setattr(PendingMetrics, "flush", lambda self, record: (
        flushed.append([step for step, _ in self._steps]), flush(self, record))[1])
    reads = _host_reads_by_step(monkeypatch)
    run = Run(config)
    result = run.run()
    run.close()
    assert result["status"] == "finished"
    assert flushed == [[1, 2, 3], [4, 5], [6], [7, 8]]  # logging at 3 and 6, checkpoint at 5, the end at 8
    assert sorted(step for step in reads if step) == [3, 5, 6, 8]
    assert [r["step"] for r in read_metrics(tmp_path / "run")] == [3, 6, 8]
    assert sorted(int(p.name) for p in (tmp_path / "run" / "checkpoints").iterdir()) == [5, 8]


@pytest.mark.slow
def test_a_diverged_run_stops_at_the_step_that_diverged_before_saving_past_it(world, tmp_path, caplog):
    config = _in_process_config(world, tmp_path / "run", 12)
    config.optimizer.learning_rate = 1e30  # the first update overflows: every later loss is NaN and is skipped
    config.grad_accumulation = 1
    config.max_bad_steps = 2
    config.log_every_steps, config.checkpoint.every_steps = 10, 2
    run = Run(config)
    with pytest.raises(TrainingDiverged, match="3 consecutive micro-batches .* stopped at step 4 without saving, "
                                               r"and the last checkpoint \(2\) is intact"):
        run.run()
    run.close()
    assert sorted(int(p.name) for p in (tmp_path / "run" / "checkpoints").iterdir()) == [2]
    assert [r.getMessage().split(":")[0] for r in caplog.records if "non-finite" in r.getMessage()] == [
        "step 2", "step 3", "step 4"]


def _train(world, workdir, steps, *overrides):
    return subprocess.run(_command(world, workdir, steps) + list(overrides), capture_output=True, text=True,
                          env=RUN_ENV)


def _own_lines(stderr: str) -> list[str]:
    """stderr without the progress bar."""
    return [line for line in stderr.replace("\r", "\n").splitlines() if line and not line.startswith("train:")]


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


SCANNED, WITH_CHANGES = "--config.model.backbone.scan_layers=True", "--config.resume_with_changes=True"


@pytest.mark.slow
def test_a_resume_in_the_other_parameter_layout_is_refused_and_leaves_the_checkpoints_as_they_are(world, straight,
                                                                                                 tmp_path):
    per_layer = tmp_path / "per_layer"
    shutil.copytree(straight, per_layer)
    before = _listing(per_layer / "checkpoints")
    refused = _train(world, per_layer, 8, SCANNED, WITH_CHANGES)
    assert refused.returncode == 2 and _own_lines(refused.stderr) == [
        f"error: config.model: the checkpoints in {per_layer / 'checkpoints'} hold the parameters of another "
        "layout: model.backbone.scan_layers True (checkpoints: False); set it back to resume this workdir (its "
        "checkpoints are left as they are), or train in a new workdir"], refused.stderr[-3000:]
    assert _listing(per_layer / "checkpoints") == before == ["4", "8"]
    again = _train(world, per_layer, 8)  # the command that made them
    assert again.returncode == 0 and "at step 8" in again.stderr, again.stderr[-3000:]

    scanned = tmp_path / "scanned"
    made = _train(world, scanned, 4, SCANNED)
    assert made.returncode == 0, made.stderr[-3000:]
    refused = _train(world, scanned, 4, WITH_CHANGES)
    assert refused.returncode == 2 and "model.backbone.scan_layers False (checkpoints: True)" in refused.stderr
    assert _listing(scanned / "checkpoints") == ["4"]
    again = _train(world, scanned, 4, SCANNED)
    assert again.returncode == 0 and "at step 4" in again.stderr, again.stderr[-3000:]


@pytest.mark.slow
def test_a_workdir_whose_checkpoints_were_all_set_aside_is_refused_instead_of_trained_from_step_0(world, straight,
                                                                                                  tmp_path):
    workdir = tmp_path / "run"
    shutil.copytree(straight, workdir)
    for step in (4, 8):
        shutil.rmtree(workdir / "checkpoints" / str(step) / "state")
    damaged = _train(world, workdir, 8)
    assert damaged.returncode == 2 and _own_lines(damaged.stderr)[-1] == (
        f"error: {workdir / 'checkpoints'}: none of the checkpoints [4, 8] can be read; move the directory away to "
        "start again"), damaged.stderr[-3000:]
    again = _train(world, workdir, 8)
    assert again.returncode == 2 and _own_lines(again.stderr) == [
        f"error: config.workdir: {workdir / 'checkpoints'} holds no readable checkpoint, only the unreadable ones set "
        "aside as 4.damaged, 8.damaged; starting again would train from step 0: move them away to do so, or train in "
        "a new workdir"], again.stderr[-3000:]
    assert _listing(workdir / "checkpoints") == ["4.damaged", "8.damaged"]


@pytest.mark.slow
def test_a_diverged_run_ends_in_one_error_line_that_says_no_checkpoint_was_written(world, tmp_path):
    diverged = _train(world, tmp_path / "run", 12, "--config.optimizer.learning_rate=1e30",
                      "--config.max_bad_steps=2")
    last = _own_lines(diverged.stderr)[-1]
    assert diverged.returncode == 2 and "Traceback" not in diverged.stderr, diverged.stderr[-3000:]
    assert last.startswith("error: 3 consecutive micro-batches had a non-finite loss or gradients (more than "
                           "max_bad_steps=2); stopped at step 4 without saving, and no checkpoint was written: "), last
    assert not (tmp_path / "run" / "model").exists()
    assert not [p for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit()]


@pytest.mark.slow
def test_a_training_set_left_without_a_usable_sample_says_so(world, tmp_path):
    root = tmp_path / "msls"
    shutil.copytree(world / "msls", root)
    images = sorted(root.rglob("*.jpg"))
    for image in images[::4]:  # a quarter truncated: every tuple of 11 sequences holds one
        image.write_bytes(image.read_bytes()[:200])
    command = _command(world, tmp_path / "run", 8) + [f"--config.data.root={root}", "--config.data.on_bad_image=skip"]
    result = subprocess.run(command, capture_output=True, text=True, env=RUN_ENV)
    last = _own_lines(result.stderr)[-1]
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert last.startswith("error: data: an epoch's ") and (
        "data.on_bad_image='skip' left out at least " in last and f"nothing is left to train on in {root}" in last)


@pytest.fixture
def small_disk(tmp_path):
    """A real filesystem (a tmpfs; mounting one needs root), which `_leave_room` shrinks while a run writes to it."""
    disk = tmp_path / "small_disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(disk)], capture_output=True,
                             text=True)
    if mounted.returncode:
        pytest.skip(f"this machine does not let the tests mount a tmpfs ({mounted.stderr.strip()})")
    yield disk
    subprocess.run(["umount", "--lazy", str(disk)], check=True)


def _leave_room(disk: Path, room_kib: int) -> None:
    """Shrinks the tmpfs to what it holds plus `room_kib`."""
    used_kib = shutil.disk_usage(disk).used // 1024
    subprocess.run(["mount", "-o", f"remount,size={used_kib + room_kib}k", str(disk)], check=True)


@pytest.mark.slow
def test_a_run_stopped_by_a_full_disk_resumes_exactly_after_its_workdir_moves(world, straight, tmp_path,
                                                                             small_disk):
    full = _start(world, small_disk / "run", 8, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _wait_for_checkpoint(full, small_disk / "run" / "checkpoints", 4)
    # Room for the metrics of the next 4 steps (saving is synchronous on CPU), not for a checkpoint: one of this run
    # takes 840 to 1,076 KiB, as TensorStore happens to batch its writes (a fixed 1.6 MB disk once failed at step 4).
    _leave_room(small_disk, 256)
    stderr = full.communicate(timeout=600)[1]
    lines = [line for line in stderr.replace("\r", "\n").splitlines() if line and not line.startswith("train:")]
    assert full.returncode == 2 and len(lines) == 1, stderr[-3000:]  # one line: no traceback, no log
    assert lines[0].startswith(f"error: {small_disk / 'run' / 'checkpoints'}: cannot write the checkpoint of step 8 (")
    assert lines[0].endswith("; nothing of it was left behind; the earlier checkpoints [4] are intact"), lines[0]
    assert _listing(small_disk / "run" / "checkpoints") == ["4"]  # nothing of the refused one left behind
    moved = tmp_path / "bigger_disk" / "run"
    shutil.copytree(small_disk / "run", moved)
    resumed = subprocess.run(_command(world, moved, 8), capture_output=True, text=True, env=RUN_ENV)
    assert resumed.returncode == 0 and "at step 4" in resumed.stderr, resumed.stderr[-3000:]
    assert [r["loss"] for r in read_metrics(moved)] == [r["loss"] for r in read_metrics(straight)]
    a, b = _variables(straight), _variables(moved)
    for path in a:
        np.testing.assert_array_equal(a[path], b[path], err_msg="/".join(path))


@pytest.mark.slow
def test_a_damaged_latest_checkpoint_is_set_aside_and_the_run_resumes_from_the_one_before_from_tfds(world,
                                                                                                   straight,
                                                                                                   tmp_path):
    workdir = tmp_path / "run"
    shutil.copytree(straight, workdir)
    expected = [r["loss"] for r in read_metrics(workdir)]
    state = workdir / "checkpoints" / "8" / "state"
    shutil.rmtree(state)
    state.mkdir()  # what a disk failure or a partial copy leaves
    # Resumed from the TFDS build of the same folder: the same tuples, so the same losses.
    from_records = [f"--config.data.tfds_dir={world / 'tfds' / 'msls' / '1.0.0'}", "--config.data.source=tfds"]
    again = subprocess.run(_command(world, workdir, 8) + from_records, capture_output=True, text=True,
                           env=RUN_ENV)
    assert again.returncode == 0, again.stderr
    assert "checkpoint 8 cannot be read" in again.stderr and "8.damaged" in again.stderr
    assert "at step 4" in again.stderr and (workdir / "checkpoints" / "8.damaged").is_dir()
    assert [r["loss"] for r in read_metrics(workdir)] == expected  # steps 5-8 again, exactly
    assert TrainCheckpoints(workdir / "checkpoints", 4, 3).latest_step() == 8


@pytest.mark.slow
def test_sigterm_saves_and_stops(world, tmp_path):
    run = _start(world, tmp_path, 200, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    checkpoints = tmp_path / "checkpoints"
    _wait_for_checkpoint(run, checkpoints, 4)
    run.send_signal(signal.SIGTERM)
    stderr = run.communicate()[1]
    assert run.returncode == 143, stderr
    steps = sorted(int(p.name) for p in checkpoints.iterdir() if p.name.isdigit())
    last = read_metrics(tmp_path)[-1]["step"]
    assert steps[-1] == last and 4 <= last < 200  # saved exactly where it stopped
    assert not (tmp_path / "model").exists()  # not exported: the run is not finished


def _decoding_workers(pid: int) -> list[int]:
    """The grain worker processes a process has spawned, from any of its threads (not multiprocessing's resource
    tracker)."""
    children = [c for task in Path(f"/proc/{pid}/task").iterdir() for c in _proc_file(task / "children").split()]
    return sorted(int(c) for c in children if b"spawn_main" in _proc_file(Path(f"/proc/{c.decode()}/cmdline")))


def _proc_file(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:  # the thread or process ended meanwhile
        return b""


@pytest.mark.slow
def test_stopped_decoding_workers_end_the_run_with_one_error_line(world, tmp_path):
    log = tmp_path / "stderr.txt"
    with open(log, "w") as stderr:
        run = subprocess.Popen(_command(world, tmp_path / "run", 200) + ["--config.data.workers=2",
                                                                          "--config.data.stall_timeout=10"],
                               env=RUN_ENV, stdout=subprocess.DEVNULL, stderr=stderr)
    workers = []
    try:
        _wait_for_checkpoint(run, tmp_path / "run" / "checkpoints", 4)  # batches flow: the workers are up
        workers = _decoding_workers(run.pid)
        assert len(workers) == 2, log.read_text()[-2000:]
        for worker in workers:
            os.kill(worker, signal.SIGSTOP)  # a worker that never answers again, as a deadlocked one
        run.wait(timeout=300)
    finally:
        run.kill()
    stderr = log.read_text()
    assert run.returncode == 2, stderr[-2000:]
    assert not any(Path(f"/proc/{worker}").exists() and b"State:\tZ" not in Path(f"/proc/{worker}/status").read_bytes()
                   for worker in workers), "the stopped workers outlived the run"
    errors = [line for line in stderr.splitlines() if line.startswith("error:")]
    assert "Traceback" not in stderr and len(errors) == 1 and errors[0].startswith(
        "error: no batch came from the input pipeline in 10 s (config.data.stall_timeout); it is 2 of its 2 worker "
        f"processes alive (pids {', '.join(map(str, workers))})"), stderr[-2000:]


@pytest.mark.slow
def test_two_stage_training_with_cached_mining_learns(world, tmp_path):
    config = _load_config("configs/seq5.py", "tiny,two_stage,cached_mining")
    # Half the tiny preset's width: this world and 30 steps were tuned for it.
    config.model.backbone.update(embed_dim=32, num_heads=2, dino_num_heads=2, depth=1, dino_depth=1)
    config.data.root = str(world / "msls")
    config.data.cities = ("trondheim",)
    config.data.queries_per_epoch = 12  # 6 micro-batches of 2 per epoch
    config.workdir = str(tmp_path / "run")
    config.mesh.devices = 1
    config.mining.pool_size = 20
    config.mining.batch_size = 8
    config.checkpoint.every_steps = 6
    config.checkpoint.keep = 10
    config.validation.dataset = "msls_val_seq"
    config.validation.data_root = str(world)
    config.validation.sequence_length = 3
    config.validation.every_steps = 18  # once in the middle; always at the end
    config.max_steps = 30
    run = Run(config)
    assert run.data.steps_per_epoch == 6 and [s.end for s in run.stages] == [6, 48]
    result = run.run()
    assert result["status"] == "finished" and result["step"] == 30 and result["skipped"] == 0

    losses = [r["loss"] for r in read_metrics(tmp_path / "run")]
    assert np.mean(losses[-10:]) < 0.9 * np.mean(losses[:10]), losses  # mined negatives get harder as it learns
    # Stage 1 trained the heads alone: at its end the LoRA B matrices are still zero; stage 2 moved them.
    _, stage_one, _ = run.restore(6)
    assert _largest_lora_b(stage_one) == 0.0 and _largest_lora_b(result["state"]) > 0.0
    heads_moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()),
                               stage_one.variables["params"]["geo_salad_head"],
                               result["state"].variables["params"]["geo_salad_head"])
    assert max(jax.tree.leaves(heads_moved)) > 0
    # The mined negatives lie outside each query's negative radius.
    _, _, data_state = run.restore(30)
    mined = np.asarray(data_state["mined"])
    assert mined.shape == (len(run.data.train_set.places.queries), 3)
    for q, row in enumerate(mined):
        assert not np.isin(row, run.data.train_set.non_negatives[q]).any()
    validation = read_metrics(tmp_path / "run", f"val/{run.validation.name}")
    assert [r["step"] for r in validation][-1] == 30 and "R@1" in validation[-1]
    assert (tmp_path / "run" / "tensorboard").is_dir() and (tmp_path / "run" / "config.json").is_file()


@pytest.mark.slow
def test_single_frame_recipe_trains_only_the_last_blocks_and_heads(world, tmp_path):
    config = _load_config("configs/single_gsv.py", "tiny")
    config.data.root = str(world / "gsv")
    config.data.cities = ("Bangkok",)
    config.workdir = str(tmp_path / "run")
    config.mesh.devices = 1
    config.max_steps = 3
    config.validation.dataset = ""
    config.data.workers = 2
    run = Run(config)
    start = jax.device_get(initial_model(config, jax.random.PRNGKey(config.seed + 1))[1])
    result = run.run()
    run.close()
    assert result["status"] == "finished" and result["skipped"] == 0
    before = traverse_util.flatten_dict(start)
    after = traverse_util.flatten_dict(jax.device_get(result["state"].variables))
    moved = {"/".join(p) for p in before if not np.array_equal(before[p], after[p])}
    assert moved and all(p.startswith(("params/geo_salad_head", "params/dino_salad_head",
                                       "params/aggregator/patch_embed/blocks_1/", "params/aggregator/frame_blocks_1/"))
                         for p in moved), sorted(moved)
    assert any("patch_embed/blocks_1/" in p for p in moved) and any("frame_blocks_1/" in p for p in moved)
    records = read_metrics(tmp_path / "run")
    assert len(records) == 3 and all(np.isfinite(r["loss"]) and 0 <= r["batch_acc"] <= 1 for r in records)


def _bytes_under(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())


@pytest.mark.slow
def test_a_checkpoint_holds_what_the_stages_train_and_resumes_only_on_the_weights_it_started_from(world, tmp_path,
                                                                                                 fixtures_dir):
    """The two-stage recipe from converted VGGT weights: its checkpoint holds the heads and the adapters (trained in
    one stage or the other), not the frozen backbone; a resume puts the state back whole from the weights, and
    refuses weights other than those the checkpoint was trained on."""
    backbone = tmp_path / "vggt_tiny.safetensors"
    shutil.copy(fixtures_dir / "vggt_tiny.safetensors", backbone)
    config = _load_config("configs/seq5.py", "tiny,two_stage")
    config.init.backbone = str(backbone)
    config.data.root = str(world / "msls")
    config.data.cities = ("trondheim",)
    config.workdir = str(tmp_path / "run")
    config.mesh.devices = 1
    config.validation.dataset = ""
    run = Run(config)
    _, state, position = run._start()
    run._save(3, state, position, force=True)
    run.checkpoints.wait()
    run.close()
    saved = ocp.StandardCheckpointer().metadata(tmp_path / "run" / "checkpoints" / "3" / "state").item_metadata.tree
    assert sorted(saved["variables"]) == ["lora", "params"]
    assert sorted(saved["variables"]["params"]) == ["dino_salad_head", "geo_salad_head"]
    state_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state))
    assert _bytes_under(tmp_path / "run" / "checkpoints" / "3") < 0.5 * state_bytes

    resumed = Run(config)
    _, back, _ = resumed.restore(3)
    resumed.close()
    expected, got = (traverse_util.flatten_dict(jax.device_get(s.variables)) for s in (state, back))
    assert got.keys() == expected.keys()
    for path in expected:
        np.testing.assert_array_equal(got[path], expected[path], err_msg="/".join(path))

    tensors = load_file(str(backbone))
    key = next(k for k in sorted(tensors) if "frame_blocks" in k and tensors[k].dtype == np.float32)
    tensors[key] = tensors[key] + np.float32(1e-3)  # frozen in both stages
    save_file(tensors, str(backbone))
    other = Run(config)
    with pytest.raises(FrozenWeightsChanged, match=r"checkpoint 3 in .*checkpoints was trained on other frozen "
                                                   r"weights \(sha256 [0-9a-f]{16}\.\.\.\) than the run starts "
                                                   r"from now .*config.init.backbone='.*vggt_tiny.safetensors'"):
        other.restore(3)
    other.close()

def test_released_config_without_data_fails_fast_naming_the_key(tmp_path):
    started = time.monotonic()
    result = subprocess.run([sys.executable, str(REPO / "train.py"), "--config", str(REPO / "configs/seq5.py"),
                             f"--config.workdir={tmp_path / 'run'}"], capture_output=True, text=True,
                            env=jax_process_env())
    assert result.returncode != 0
    assert "config.data.root" in result.stderr and "msls" in result.stderr
    assert time.monotonic() - started < 60
    assert not (tmp_path / "run").exists()  # nothing written before the config was checked


@pytest.mark.parametrize("change, key", [
    (lambda c: setattr(c, "batch_size", 3), "batch_size"),
    (lambda c: setattr(c.data, "image_size", (392, 520)), "data.image_size"),
    (lambda c: setattr(c.data, "sequence_length", 0), "data.sequence_length"),
    (lambda c: setattr(c.init, "backbone", ""), "init.backbone"),
    (lambda c: setattr(c.init, "backbone", "/nonexistent/vggt"), "init.backbone"),
    (lambda c: setattr(c.mesh, "model", 3), "mesh.model"),
    (lambda c: setattr(c.validation, "data_root", "/nonexistent"), "validation.data_root"),
    (lambda c: setattr(c.loss, "name", "contrastive"), "loss.name"),
    (lambda c: setattr(c.model.backbone, "remat", "sometimes"), "model.backbone.remat"),
    (lambda c: setattr(c.model.heads, "num_clusters", 0), "model.heads.num_clusters"),
    (lambda c: setattr(c.model.backbone, "lora_alpha", float("nan")), "model.backbone.lora_alpha"),
    (lambda c: setattr(c, "max_steps", -5), "max_steps"),
])
def test_config_errors_name_the_key_to_fix(tmp_path, change, key):
    config = _load_config("configs/seq5.py", "")
    config.data.root = str(tmp_path)
    config.init.backbone = str(tmp_path)
    config.validation.data_root = str(tmp_path)
    (tmp_path / "msls").mkdir()
    config.batch_size = 8
    check_config(config, device_count=8)
    change(config)
    with pytest.raises(ValueError, match=f"config.{key}"):
        check_config(config, device_count=8)


def test_hub_ids_pass_the_weights_check_as_the_loaders_take_them(tmp_path):
    config = _load_config("configs/seq5.py", "")
    config.data.root, config.validation.data_root, config.batch_size = str(tmp_path), str(tmp_path), 8
    (tmp_path / "msls").mkdir()
    config.init.backbone = "hf://facebook/VGGT-1B"
    check_config(config, device_count=8)  # found (or refused) when loaded, as by the converter
    config.init.backbone = "facebook/VGGT-1B"  # without the prefix: a path, which does not exist
    with pytest.raises(ValueError, match="config.init.backbone: facebook/VGGT-1B does not exist"):
        check_config(config, device_count=8)


@pytest.mark.slow
def test_a_run_starts_from_converted_weights_of_its_sizes_only(fixtures_dir):
    from unipr3d_jax.training.settings import ConfigError

    config = _load_config("configs/seq5.py", "tiny")  # the tiny preset has the PyTorch fixture's sizes
    config.init.backbone = str(fixtures_dir / "vggt_tiny.safetensors")
    model, variables = initial_model(config, jax.random.PRNGKey(0))
    _, backbone = load_backbone(config.init.backbone)
    ours = traverse_util.flatten_dict(variables["params"]["aggregator"])
    for path, value in traverse_util.flatten_dict(backbone["params"]).items():
        np.testing.assert_array_equal(ours[path], value)
    assert model.backbone.lora_rank == 4 and "lora" in variables
    config.model.backbone.dino_num_heads = 2
    with pytest.raises(ConfigError, match=r"dino_num_heads 4 \(config: 2\)"):
        initial_model(config, jax.random.PRNGKey(0))
