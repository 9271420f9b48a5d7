"""The recipes against the machines they are meant for, by `python -m unipr3d_jax.plan` (compile-only, on this
CPU): the seq5 and GSV train steps and eval's forward pass on TPU v5e and v5p slices, 8 x H100, one A100 80 GB and
one RTX 4090, each with XLA's attention and with the platform's fused kernel (what an unset attention_implementation
is there, where the kernel takes the inputs: float32 steps fall back to XLA's).

    python benchmarks/plan.py                      # every case (hours on 2 cores; --missing resumes)
    python benchmarks/plan.py --only eval --only rtx4090   # the cases whose name holds every word given
    python benchmarks/plan.py --case "eval h100:8 default"  # the case of that name

Each case runs the command itself and its verdicts are merged into results/plan.json (cases run earlier are kept),
rendered by `python benchmarks/tables.py` as the "plan" table of benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")  # the machine's description: this CPU, not a CUDA plugin's check

from common import RESULTS, report  # noqa: E402

GIB = 2 ** 30
XLA, CUDNN, SPLASH = (f"--config.model.backbone.attention_implementation={k}" for k in ("xla", "cudnn", "splash"))
EVAL_XLA, EVAL_CUDNN, EVAL_SPLASH = (f"--config.attention_implementation={k}" for k in ("xla", "cudnn", "splash"))
# The settings the recipes had before the accelerator defaults (float32, no rematerialisation), kept for comparison
NO_REMAT, FLOAT32 = "--config.model.backbone.remat=none", "--config.model.backbone.compute_dtype=float32"
# The 24 layer pairs as one scanned block: a TPU train step compiles in minutes instead of most of an hour here, and
# the roofline counts its loop body once per layer pair (the A100's seq5 rows compare the two layouts: 1 % apart)
SCAN = "--config.model.backbone.scan_layers=True"
DOTS = "--config.model.backbone.remat=dots"

# (config, target, batch (None: the config's), settings, search the largest batch); the train recipes' batches
# are rounded to the data axis where it has more devices than the recipe's batch divides. A train step takes
# minutes to compile, so the search runs where a fit is in reach (memory scales with the batch: seq5 at batch 3
# needs some 30 times an A100).
CASES = [
    ("eval", "rtx4090:1", None, (EVAL_XLA,), True), ("eval", "rtx4090:1", None, (EVAL_CUDNN,), True),
    ("eval", "h100:1", None, (EVAL_XLA,), False), ("eval", "h100:1", None, (EVAL_CUDNN,), False),
    ("seq5", "a100-80:1", None, (XLA, FLOAT32, NO_REMAT), False),
    ("seq5:bf16", "a100-80:1", None, (CUDNN, NO_REMAT), False),
    ("single_gsv", "a100-80:1", None, (XLA, FLOAT32, NO_REMAT), False),
    ("single_gsv:bf16", "a100-80:1", None, (CUDNN, NO_REMAT), True),
    ("eval", "v5e:2x4", None, (EVAL_XLA,), False), ("eval", "v5e:2x4", None, (EVAL_SPLASH,), False),
    ("seq5", "v5e:2x4", 8, (XLA, FLOAT32, NO_REMAT), False), ("seq5:bf16", "v5e:2x4", 8, (SPLASH, NO_REMAT), False),
    ("single_gsv", "v5e:2x4", 16, (XLA, FLOAT32, NO_REMAT), False),
    ("single_gsv:bf16", "v5e:2x4", 16, (SPLASH, NO_REMAT), False),
    ("seq5", "h100:8", 8, (XLA, FLOAT32, NO_REMAT), False), ("seq5:bf16", "h100:8", 8, (CUDNN, NO_REMAT), False),
    ("single_gsv", "h100:8", 16, (XLA, FLOAT32, NO_REMAT), False),
    ("single_gsv:bf16", "h100:8", 16, (CUDNN, NO_REMAT), False),
    ("eval", "v5p:2x2x1", None, (EVAL_XLA,), False), ("eval", "v5p:2x2x1", None, (EVAL_SPLASH,), False),
    ("seq5", "v5p:2x2x1", 4, (XLA, FLOAT32, NO_REMAT), False), ("seq5:bf16", "v5p:2x2x1", 4, (SPLASH, NO_REMAT), False),
    ("single_gsv", "v5p:2x2x1", 16, (XLA, FLOAT32, NO_REMAT), False),
    ("single_gsv:bf16", "v5p:2x2x1", 16, (SPLASH, NO_REMAT), False),
    # Today's defaults, nothing overridden: bfloat16, the platform's fused kernel, every aggregator block
    # rematerialised in training (the largest batches on the A100, 3 and 44, are benchmarks/README.md's, found by
    # --find-batch on 2026-12-21)
    ("seq5", "a100-80:1", None, (), False), ("single_gsv", "a100-80:1", None, (), False),
    ("eval", "rtx4090:1", None, (), False),
    ("seq5:scan", "a100-80:1", None, (), False),  # the 24 layer pairs as one scanned block
    # Today's defaults on every target, every kernel costed by the roofline; batches as above
    ("eval", "a100-80:1", None, (), False), ("eval", "h100:8", None, (), False),
    ("eval", "v5e:2x4", None, (), False), ("eval", "v5p:2x2x1", None, (), False),
    ("single_gsv", "rtx4090:1", None, (), False), ("seq5", "rtx4090:1", None, (), False),
    ("single_gsv", "h100:8", 16, (), False), ("seq5", "h100:8", 8, (), False),
    ("seq5", "v5p:2x2x1", 4, (SCAN,), False), ("seq5", "v5e:2x4", 8, (SCAN,), False),
    ("single_gsv", "v5p:2x2x1", 16, (), False), ("single_gsv", "v5e:2x4", 16, (), False),  # (1)
    ("seq5", "v5p:2x2x1", 4, (), False), ("seq5", "v5e:2x4", 8, (), False),
    # The GSV step keeping its matmul outputs instead of recomputing every block (what --find-remat tries second)
    ("single_gsv", "a100-80:1", None, (DOTS,), False), ("single_gsv", "h100:8", 16, (DOTS,), False),
    # A pod slice: 64 chips on 16 hosts, the GSV recipe's batch rounded up to the data axis
    ("eval", "v5p:4x4x4", 64, (), False), ("single_gsv", "v5p:4x4x4", 64, (), False),
]
# (1) The GSV recipe trains single layers (frame_blocks_23), which the scanned layout cannot select: its TPU steps
# compile unrolled.


def case_name(config: str, target: str, settings: tuple) -> str:
    kernel = _setting(settings, "attention_implementation")
    remat = _setting(settings, "remat")
    return (f"{config} {target} {kernel}" + ("" if remat == "default" else f" remat={remat}")
            + (" scan" if SCAN in settings else ""))


def _setting(settings: tuple, key: str) -> str:
    return next((s.rsplit("=", 1)[1] for s in settings if key in s), "default")


def run_case(config: str, target: str, batch: int | None, settings: tuple, search: bool) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "plan.json"
        command = [sys.executable, "-m", "unipr3d_jax.plan", "--config", config, "--target", target,
                   "--json", str(out), *settings]
        command += [f"--batch-size={batch}"] if batch else []
        command += ["--find-batch"] if search else []
        print("$", " ".join(command[1:]), flush=True)
        run = subprocess.run(command, capture_output=True, text=True)
        table_lines = [line for line in run.stdout.splitlines() if " | " in line]
        print("\n".join(table_lines[1:]), flush=True)
        if run.returncode != 0:
            error = run.stderr.strip().splitlines()[-1] if run.stderr.strip() else f"exit status {run.returncode}"
            return {"case": case_name(config, target, settings), "config": config, "target": target,
                    "error": error}
        result = json.loads(out.read_text())
    verdict = result["verdicts"][0]
    found = result["largest_batch"].get(target, {}).get("largest_batch") if search else None
    versions = result["machine"]["versions"]

    def gib(key):
        return None if verdict[key] is None else verdict[key] / GIB

    return {"case": case_name(config, target, settings), "config": config, "program": verdict["program"],
            "target": target, "devices": verdict["devices"], "batch": verdict["batch_size"],
            "images_per_batch": verdict["images_per_batch"], "dtype": verdict["compute_dtype"],
            "attention": verdict["attention"], "fused_calls": verdict["fused_calls"],
            "remat": None if verdict["program"] != "train_step" else _setting(settings, "remat"),
            "argument_gib": gib("argument_bytes"), "temp_gib": gib("temp_bytes"), "total_gib": gib("total_bytes"),
            "usable_gib": verdict["usable_bytes"] / GIB, "fits": verdict["fits"], "searched": search,
            "largest_batch": found, "tflop_per_step": None if verdict["flops"] is None else verdict["flops"] / 1e12,
            "model_tflop_per_step": None if verdict.get("model_flops") is None else verdict["model_flops"] / 1e12,
            "estimated_s": verdict["estimated_seconds"], "mfu_bound": verdict["mfu"],
            "roofline_s": verdict["roofline_seconds"], "roofline_mfu": verdict["roofline_mfu"],
            "breakdown_s": verdict["breakdown"],
            "compile_s": verdict["compile_seconds"], "compiler_message": verdict["message"],
            "jax": versions.get("jax"), "libtpu": versions.get("libtpu"),
            "cuda_plugin": versions.get("jax-cuda12-plugin"), "date": result["date"]}


def _save(path: Path, kept: dict) -> None:
    RESULTS.mkdir(exist_ok=True)
    previous = json.loads(path.read_text()) if path.is_file() else {}
    path.write_text(json.dumps({"machine": previous.get("machine", {}), "results": list(kept.values())}, indent=2)
                    + "\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", action="append", default=[], help="run the cases whose name holds this word")
    parser.add_argument("--case", action="append", default=[], help="run the case of exactly this name")
    parser.add_argument("--missing", action="store_true", help="only the cases results/plan.json does not hold")
    args = parser.parse_args()
    path = RESULTS / "plan.json"
    kept = {r["case"]: r for r in json.loads(path.read_text())["results"]} if path.is_file() else {}
    for config, target, batch, settings, search in CASES:
        name = case_name(config, target, settings)
        chosen = name in args.case if args.case else all(word in name for word in args.only)
        if chosen and not (args.missing and name in kept):
            kept[name] = run_case(config, target, batch, settings, search)
            kept[name]["recorded"] = datetime.datetime.now().isoformat(timespec="seconds")
            _save(path, kept)  # a long run keeps what it has
    order = [case_name(c, t, s) for c, t, _, s, _ in CASES]
    rows = sorted(kept.values(), key=lambda r: order.index(r["case"]) if r["case"] in order else len(order))
    report("plan", rows, ["case", "batch", "total_gib", "usable_gib", "fits", "largest_batch", "tflop_per_step",
                          "model_tflop_per_step", "estimated_s", "mfu_bound", "roofline_s", "roofline_mfu", "compile_s", "error"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
