"""Training metrics: metrics.jsonl and TensorBoard event files, written without importing torch."""

import json
import struct
import subprocess
import sys

from tensorboardX.proto.event_pb2 import Event

WRITE = """
import sys
from pathlib import Path
from unipr3d_jax.training.metrics_log import MetricsLog
log = MetricsLog(Path(sys.argv[1]))
log.write(3, "train", {"loss": 0.25, "lr": 1e-3})
log.close()
print("torch" in sys.modules)
"""


def _events(path):
    """The records of a TensorBoard events file (TFRecord framing: length, its CRC, data, its CRC)."""
    data, events = path.read_bytes(), []
    while data:
        (length,) = struct.unpack("<Q", data[:8])
        events.append(Event.FromString(data[12:12 + length]))
        data = data[12 + length + 4:]
    return events


def test_records_reach_both_files_and_torch_is_not_imported(tmp_path):
    run = subprocess.run([sys.executable, "-c", WRITE, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() == "False"  # installed here (the dev extra), so tensorboardX would import it
    assert json.loads((tmp_path / "metrics.jsonl").read_text()) == {"step": 3, "kind": "train", "loss": 0.25,
                                                                    "lr": 1e-3}
    (events_file,) = (tmp_path / "tensorboard").iterdir()
    scalars = {(e.step, v.tag): v.simple_value for e in _events(events_file) for v in e.summary.value}
    assert scalars.keys() == {(3, "train/loss"), (3, "train/lr")}
    assert scalars[3, "train/loss"] == 0.25 and abs(scalars[3, "train/lr"] - 1e-3) < 1e-9
