"""Training metrics to a JSONL file and TensorBoard event files (tensorboardX: no TensorFlow needed)."""

from __future__ import annotations

import contextlib
import json
import sys
import time
from pathlib import Path

import jax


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

    def __init__(self, workdir: Path):
        self._active = jax.process_index() == 0
        if not self._active:
            return
        # tensorboardX's plain events file: its SummaryWriter adds a writer thread and an exit hook, which retry (and
        # print) a flush that a full disk refused
        with _torch_unimportable():
            from tensorboardX.event_file_writer import EventsWriter

        self._jsonl = open(Path(workdir) / "metrics.jsonl", "a")
        (Path(workdir) / "tensorboard").mkdir(exist_ok=True)
        self._tensorboard = EventsWriter(str(Path(workdir) / "tensorboard" / "events"))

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
        except OSError as error:
            raise OSError(f"{self._jsonl.name}: cannot write the {kind} metrics of step {step} ({error})") from error

    def close(self) -> None:
        if self._active:
            self._jsonl.close()
            self._tensorboard.close()


def read_metrics(workdir: Path, kind: str = "train") -> list[dict]:
    """The records of one kind, the last one kept where a resumed run wrote a step again."""
    by_step = {}
    path = Path(workdir) / "metrics.jsonl"
    for line in path.read_text().splitlines():
        record = json.loads(line)
        if record["kind"] == kind:
            by_step[record["step"]] = record
    return [by_step[s] for s in sorted(by_step)]
