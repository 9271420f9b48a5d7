"""Training metrics to a JSONL file and TensorBoard event files (tensorboardX: no TensorFlow needed).

In a bucket, where an object cannot be appended to, both files are kept in a local folder and uploaded whole after
every record (each upload replaces the object atomically; a kill loses at most the record being written)."""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

import jax

from unipr3d_jax.locations import is_bucket, location, upload


@contextlib.contextmanager
def _torch_unimportable():
    """tensorboardX's package imports torch where it is installed (2 to 3 s of a run's start), only to accept torch
    tensors, which these records never are; a None in sys.modules makes that import fail as if torch were absent."""
    if "torch" in sys.modules:
        yield
        return
    sys.modules["torch"] = None
    try:
        yield
    finally:
        del sys.modules["torch"]


class MetricsLog:
    """Writes from process 0 only; `metrics.jsonl` gets one line per record, appended across resumes."""

    def __init__(self, workdir):
        self._active = jax.process_index() == 0
        if not self._active:
            return
        self._workdir = location(workdir, "workdir")
        self._mirror = None  # the local folder of a bucket workdir's files
        folder = self._workdir
        if is_bucket(self._workdir):
            self._mirror = tempfile.TemporaryDirectory(prefix="unipr3d-metrics-")
            folder = Path(self._mirror.name)
            if (self._workdir / "metrics.jsonl").is_file():
                (folder / "metrics.jsonl").write_bytes((self._workdir / "metrics.jsonl").read_bytes())
        # tensorboardX's plain events file: its SummaryWriter adds a writer thread and an exit hook, which retry (and
        # print) a flush that a full disk refused
        with _torch_unimportable():
            from tensorboardX.event_file_writer import EventsWriter

        self._jsonl = open(folder / "metrics.jsonl", "a")
        (folder / "tensorboard").mkdir(exist_ok=True)
        self._tensorboard = EventsWriter(str(folder / "tensorboard" / "events"))

    def write(self, step: int, kind: str, values: dict) -> None:
        if not self._active:
            return
        from tensorboardX.proto.event_pb2 import Event
        from tensorboardX.summary import scalar

        values = {k: float(v) for k, v in values.items()}
        try:
            self._jsonl.write(json.dumps({"step": step, "kind": kind, **values}) + "\n")
            self._jsonl.flush()
            for name, value in values.items():
                self._tensorboard.write_event(Event(wall_time=time.time(), step=step,
                                                    summary=scalar(f"{kind}/{name}", value)))
            self._tensorboard.flush()  # TensorBoard shows each record as it comes
            self._upload()
        except OSError as error:
            raise OSError(f"{self._workdir / 'metrics.jsonl'}: cannot write the {kind} metrics of step {step} "
                          f"({error})") from error

    def _upload(self) -> None:
        if self._mirror is None:
            return
        upload(self._jsonl.name, self._workdir / "metrics.jsonl")
        for events in (Path(self._mirror.name) / "tensorboard").iterdir():  # this run's one events file
            upload(events, self._workdir / "tensorboard" / events.name)

    def close(self) -> None:
        if self._active:
            self._jsonl.close()
            self._tensorboard.close()
            if self._mirror is not None:
                self._mirror.cleanup()


def read_metrics(workdir: Path, kind: str = "train") -> list[dict]:
    """The records of one kind, the last one kept where a resumed run wrote a step again."""
    by_step = {}
    path = location(workdir, "workdir") / "metrics.jsonl"
    for line in path.read_text().splitlines():
        record = json.loads(line)
        if record["kind"] == kind:
            by_step[record["step"]] = record
    return [by_step[s] for s in sorted(by_step)]
