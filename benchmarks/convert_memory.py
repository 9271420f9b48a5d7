"""Peak memory and time of converting a full-size VGGT-1B checkpoint.

Writes a synthetic checkpoint with the real layout (tests/fixtures/vggt_full_keys.json: 1,797 tensors,
1.26 B parameters, random values) into a temporary directory, converts it with `python -m unipr3d_jax.convert` in
a child process and reports the child's peak resident memory against the checkpoint size. Needs about 10 GB of disk.

    python benchmarks/convert_memory.py [--format safetensors|pt]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import report

KEYS_FILE = Path(__file__).parents[1] / "tests" / "fixtures" / "vggt_full_keys.json"


def write_safetensors(path: Path, layout: list[dict], rng) -> None:
    """Streams tensors to disk one at a time, so the writer never holds the whole checkpoint."""
    header, offset = {"__metadata__": {"format": "pt"}}, 0
    for entry in layout:
        size = int(np.prod(entry["shape"])) * 4
        header[entry["key"]] = {"dtype": "F32", "shape": entry["shape"], "data_offsets": [offset, offset + size]}
        offset += size
    encoded = json.dumps(header, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)
    with open(path, "wb") as f:
        f.write(len(encoded).to_bytes(8, "little"))
        f.write(encoded)
        for entry in layout:
            f.write(rng.standard_normal(entry["shape"], dtype=np.float32).tobytes())


def write_pt(path: Path, layout: list[dict], rng) -> None:
    import torch

    torch.save({e["key"]: torch.from_numpy(rng.standard_normal(e["shape"], dtype=np.float32)) for e in layout}, path)


def write_checkpoint(path: Path, fmt: str) -> None:
    layout = json.loads(KEYS_FILE.read_text())["keys"]
    (write_safetensors if fmt == "safetensors" else write_pt)(path, layout, np.random.default_rng(0))


def converter_peak_rss(source: Path, destination: Path) -> int:
    """Runs the converter CLI in a child process and returns that child's own peak RSS in bytes."""
    child = subprocess.Popen([sys.executable, "-m", "unipr3d_jax.convert", str(source), str(destination),
                              "--dino-num-heads", "16"])
    _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode:
        raise SystemExit(f"conversion failed with exit code {child.returncode}")
    return usage.ru_maxrss * 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--format", choices=["safetensors", "pt"], default="safetensors")
    parser.add_argument("--tmpdir", help="where to write the ~5 GB checkpoint and its conversion")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=args.tmpdir) as tmp:
        source = Path(tmp) / f"model.{args.format}"
        start = time.perf_counter()
        # Written by a separate process: a child forked from a parent that held the whole checkpoint in memory
        # would start with the parent's peak RSS and spoil the measurement.
        writer = multiprocessing.get_context("spawn").Process(target=write_checkpoint, args=(source, args.format))
        writer.start()
        writer.join()
        if writer.exitcode:
            raise SystemExit(f"writing the synthetic checkpoint failed with exit code {writer.exitcode}")
        write_s = time.perf_counter() - start
        start = time.perf_counter()
        peak_bytes = converter_peak_rss(source, Path(tmp) / "converted")
        convert_s = time.perf_counter() - start
        checkpoint_bytes = source.stat().st_size
        converted_bytes = sum(p.stat().st_size for p in (Path(tmp) / "converted").rglob("*") if p.is_file())
    row = {"format": args.format, "tensors": len(json.loads(KEYS_FILE.read_text())["keys"]),
           "checkpoint_GB": checkpoint_bytes / 1e9, "converted_GB": converted_bytes / 1e9,
           "peak_rss_GB": peak_bytes / 1e9, "peak_over_checkpoint": peak_bytes / checkpoint_bytes,
           "write_s": write_s, "convert_s": convert_s}
    report(f"convert_memory_{args.format}", [row], list(row))


if __name__ == "__main__":
    main()
