"""Training on two JAX processes (one CPU device each, jax.distributed over gloo) with cached mining and validation
during training gives the losses and exported parameters of one process with two devices within float32 rounding,
and its validation recalls (tests/manual/two_hosts.py, run here as a user would); two processes with their workdir in
a bucket, killed mid-epoch, resume to the losses of a run never stopped."""

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).parent.parent


def test_two_processes_train_and_validate_like_one_process_with_two_devices(tmp_path):
    finished = subprocess.run([sys.executable, str(REPO / "tests" / "manual" / "two_hosts.py"), str(tmp_path)],
                              capture_output=True, text=True, timeout=900, check=False)
    assert finished.returncode == 0, (finished.stdout[-2000:], finished.stderr[-3000:])
    assert "same validation recalls: True" in finished.stdout, finished.stdout[-2000:]


def _seq5_on_two_processes(root: Path, workdir, env: dict, logs: Path) -> list[subprocess.Popen]:
    """The two processes of a seq5 run; each one's stderr goes to <logs>-<process>.txt."""
    sys.path.insert(0, str(REPO / "tests"))
    from fakes.network import free_port

    address = f"localhost:{free_port()}"
    return [subprocess.Popen(
        [sys.executable, str(REPO / "train.py"), "--config", f"{REPO / 'configs/seq5.py'}:tiny",
         f"--config.data.root={root}", "--config.data.cities=('trondheim',)", f"--config.workdir={workdir}",
         "--config.max_steps=6", "--config.checkpoint.every_steps=3", "--config.validation.dataset=",
         "--config.model.backbone.depth=1", "--config.model.backbone.dino_depth=1",
         "--config.distributed.enabled=True", f"--config.distributed.coordinator_address={address}",
         "--config.distributed.num_processes=2", f"--config.distributed.process_id={i}"],
        env=env, stdout=subprocess.DEVNULL, stderr=open(f"{logs}-{i}.txt", "w"), cwd=logs.parent) for i in range(2)]


def test_two_processes_with_their_workdir_in_a_bucket_killed_mid_epoch_resume_to_the_same_run(tmp_path, gcs):
    import json
    import signal
    import time

    import jax
    import numpy as np

    from jax_processes import jax_process_env
    from unipr3d_jax import load_unipr3d
    from unipr3d_jax.data.synthetic import write_msls
    from unipr3d_jax.locations import location
    from unipr3d_jax.training.metrics_log import read_metrics

    write_msls(tmp_path / "msls", cities=("trondheim", "cph", "sf"), frames=40, spacing=3.0, sequence_length=20,
               size_hw=(56, 70))
    env = jax_process_env(1, JAX_CPU_COLLECTIVES_IMPLEMENTATION="gloo")
    straight = _seq5_on_two_processes(tmp_path / "msls", tmp_path / "straight", env, tmp_path / "straight")
    assert [h.wait(timeout=600) for h in straight] == [0, 0], (tmp_path / "straight-0.txt").read_text()[-3000:]
    workdir = location(gcs.make_bucket("pod-runs")) / "seq5"
    killed = _seq5_on_two_processes(tmp_path / "msls", workdir, env, tmp_path / "killed")
    deadline = time.monotonic() + 600
    while not (workdir / "checkpoints" / "3" / "commit_success.txt").exists() and time.monotonic() < deadline and (
            all(h.poll() is None for h in killed)):
        time.sleep(0.05)
    for host in killed:
        host.send_signal(signal.SIGKILL)
    assert [h.wait() for h in killed] == [-signal.SIGKILL] * 2, "the run finished before it could be killed"
    assert not (workdir / "checkpoints" / "6").exists()
    assert json.loads((workdir / "train.lock").read_text())["pid"] == killed[0].pid  # taken over on resume
    resumed = _seq5_on_two_processes(tmp_path / "msls", workdir, env, tmp_path / "resumed")
    assert [h.wait(timeout=600) for h in resumed] == [0, 0], (tmp_path / "resumed-0.txt").read_text()[-3000:]
    assert "at step 3" in (tmp_path / "resumed-0.txt").read_text()
    assert [r["loss"] for r in read_metrics(workdir)] == [r["loss"] for r in read_metrics(tmp_path / "straight")]
    resumed_model, straight_model = (load_unipr3d(w / "model")[1] for w in (workdir, tmp_path / "straight"))
    for a, b in zip(jax.tree.leaves(resumed_model), jax.tree.leaves(straight_model)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not (workdir / "train.lock").exists() and not list(tmp_path.glob("gs:*"))
