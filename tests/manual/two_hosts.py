"""Two hosts on one machine (about 100 s on a 2-core AMD EPYC; the suite runs it through
tests/test_multiprocess_training.py): two JAX processes, one CPU device each, connected through jax.distributed
(gloo), train the tiny recipe at depth 1 with cached mining and validation on msls_val_seq (every process describes
its share); the losses and the exported parameters must equal those of one process with two devices within float32
rounding (the programs differ), and the validation recalls must be the same. (tests/test_multiprocess_eval.py checks
eval.py the same way.)

    .venv/bin/python tests/manual/two_hosts.py SCRATCH_DIR
"""

import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
from flax import traverse_util

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))
from fakes.network import free_port  # noqa: E402
from jax_processes import jax_process_env  # noqa: E402
from numerics import FLOAT32_ATOL  # noqa: E402


def _command(root: Path, workdir: Path, *extra: str) -> list[str]:
    return [sys.executable, str(REPO / "train.py"), "--config", f"{REPO / 'configs/seq5.py'}:tiny,cached_mining",
            f"--config.data.root={root}", "--config.data.cities=('trondheim',)", f"--config.workdir={workdir}",
            "--config.max_steps=6", "--config.checkpoint.every_steps=3", "--config.validation.dataset=msls_val_seq",
            f"--config.validation.data_root={root.parent}", "--config.validation.sequence_length=3",
            "--config.validation.every_steps=3", "--config.mining.pool_size=10", "--config.mining.batch_size=2",
            "--config.model.backbone.depth=1", "--config.model.backbone.dino_depth=1", *extra]


def main(out: Path) -> int:
    from unipr3d_jax import load_unipr3d
    from unipr3d_jax.data.registry import load_dataset
    from unipr3d_jax.data.synthetic import write_msls
    from unipr3d_jax.training.metrics_log import read_metrics

    root = out / "msls"
    if not root.exists():
        write_msls(root, cities=("trondheim", "cph", "sf"), frames=40, spacing=3.0, sequence_length=20,
                   size_hw=(56, 70))
    one_device_each = jax_process_env(1, JAX_CPU_COLLECTIVES_IMPLEMENTATION="gloo")
    address = f"localhost:{free_port()}"  # one coordinator for both processes
    hosts = [subprocess.Popen(_command(root, out / "two_processes", "--config.distributed.enabled=True",
                                       f"--config.distributed.coordinator_address={address}",
                                       "--config.distributed.num_processes=2", f"--config.distributed.process_id={i}"),
                              env=one_device_each) for i in range(2)]
    if any(h.wait() for h in hosts):
        return 1
    two_devices = jax_process_env(2)
    if subprocess.run(_command(root, out / "one_process"), env=two_devices).returncode:
        return 1
    losses = [[r["loss"] for r in read_metrics(out / name)] for name in ("two_processes", "one_process")]
    validation = "val/" + load_dataset("msls_val_seq", root.parent, 3).name
    recalls = [[{k: v for k, v in r.items() if k.startswith("R@")} for r in read_metrics(out / name, validation)]
               for name in ("two_processes", "one_process")]
    params = [traverse_util.flatten_dict(jax.device_get(load_unipr3d(out / name / "model")[1]))
              for name in ("two_processes", "one_process")]
    loss_gap = float(np.abs(np.subtract(*losses)).max())
    param_gap = max(float(np.abs(params[0][k] - params[1][k]).max()) for k in params[0])
    print(f"losses {losses[0]}\nvalidation {recalls[0]}\nlargest loss difference {loss_gap}, largest parameter "
          f"difference {param_gap}, same validation recalls: {recalls[0] == recalls[1]}")
    close = loss_gap <= FLOAT32_ATOL and param_gap <= FLOAT32_ATOL
    return 0 if close and recalls[0] == recalls[1] and recalls[0] else 1


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
