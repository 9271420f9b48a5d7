"""The planner's verdicts as a table on the terminal and as JSON, with the versions and the machine that made them."""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import sys
import tempfile
from importlib import metadata
from pathlib import Path

import jax

from unipr3d_jax.attention import FUSED_KERNEL_PLATFORM
from unipr3d_jax.locations import LocationError, atomic_write, is_bucket, location
from unipr3d_jax.plan.compiled import MAX_BATCH, Verdict, compile_for, find_batch, program_flops
from unipr3d_jax.plan.programs import build, check_settings, counting_config, is_training_config
from unipr3d_jax.plan.targets import Target, resolve

GIB = 2 ** 30


def plan(config, config_name: str, target_names, batch_size: int | None, search: bool,
         show_breakdown: bool = False, find_remat: bool = False) -> dict:
    """Compiles the config's program for every target (and searches the largest batch with `search`, and a train
    step's least rematerialisation that fits with `find_remat`), printing each verdict as it comes (with the
    roofline's breakdown when `show_breakdown`); the whole result for `write_json`."""
    rows, largest, least = [], {}, {}
    if find_remat and not is_training_config(config):
        raise ValueError("--find-remat: eval's forward pass has no backward pass to rematerialise; give a training "
                         "recipe")
    targets = [resolve(name) for name in target_names]  # every name and setting checked before minutes of compiling
    for target in targets:
        try:
            check_settings(config, target.count, batch_size)
        except ValueError as error:
            raise ValueError(f"{error} (on {target.name})") from None
    print(header(), flush=True)
    for target in targets:
        _say(f"compiling {config_name} for {target.name} ({target.count} x {target.chip}) ...")
        verdict = counted(config, target, compile_for(target, build(config, target.devices, batch_size)))
        rows.append(dict(dataclasses.asdict(verdict), config=config_name, mfu=mfu(verdict, target),
                         roofline_mfu=roofline_mfu(verdict, target)))
        print(table_row(config_name, verdict, target), flush=True)
        if show_breakdown:
            print(breakdown_lines(verdict), flush=True)
        if find_remat:
            least[target.name] = least_remat(config, config_name, target, verdict.batch_size)
        if search:
            found, tried = find_batch(config, target, verdict.batch_size, known=(verdict,),
                                      on_verdict=lambda v, t=target: print(table_row(config_name, v, t), flush=True))
            ceiling = at_ceiling(found, tried)
            largest[target.name] = {"largest_batch": found, "at_search_ceiling": ceiling,
                                    "tried": [dataclasses.asdict(v) for v in tried]}
            _say(f"{config_name} on {target.name}: largest batch that fits: {found if found else 'none'}"
                 + (f", the search's ceiling ({MAX_BATCH}): larger batches were not tried" if ceiling else ""))
    return {"config": config_name, "verdicts": rows, "largest_batch": largest, "least_remat": least,
            "machine": machine(), "date": datetime.date.today().isoformat()}


# Rematerialisation policies (config.model.backbone.remat), from the least recomputation to the most
REMAT_BY_RECOMPUTATION = ("none", "dots", "full")


def least_remat(config, config_name: str, target: Target, batch_size: int) -> dict:
    """The train step's policy with the least recomputation that fits `target` at `batch_size`, by compiling each in
    turn until one fits, printing each verdict: {"remat" (None if none fits), "recomputed" (its share of the
    step's FLOPs), "tried" (the verdicts, with their policy)}."""
    tried = []
    for policy in REMAT_BY_RECOMPUTATION:
        trial = config.copy_and_resolve_references()
        trial.model.backbone.remat = policy
        verdict = counted(trial, target, compile_for(target, build(trial, target.devices, batch_size)))
        tried.append(dict(dataclasses.asdict(verdict), remat=policy))
        print(table_row(f"{config_name} remat={policy}", verdict, target), flush=True)
        if verdict.fits:
            recomputed = 1 - verdict.model_flops / verdict.flops if verdict.flops and verdict.model_flops else None
            _say(f"{config_name} on {target.name} at batch {batch_size}: the least recomputation that fits is "
                 f"remat={policy}" + ("" if recomputed is None else f" ({recomputed:.0%} of the step's FLOPs "
                                                                    "recomputed)")
                 + f": --config.model.backbone.remat={policy}")
            return {"remat": policy, "recomputed": recomputed, "tried": tried}
    _say(f"{config_name} on {target.name} at batch {batch_size}: no rematerialisation policy fits "
         f"({', '.join(REMAT_BY_RECOMPUTATION)} tried)")
    return {"remat": None, "recomputed": None, "tried": tried}


def counted(config, target: Target, verdict: Verdict) -> Verdict:
    """The verdict with its program's FLOPs counted whole (`programs.counting_config`), as run and without
    recomputation (`model_flops`, what MFU counts as useful work)."""
    training = is_training_config(config)
    whole = not (uses_fused_kernel(verdict) or (verdict.attention == "default" and verdict.message)  # (1)
                 or training and config.model.backbone.scan_layers)
    # (1) unset attention that ran out of the TPU's memory may have held a kernel
    flops = verdict.flops if whole else _lowered_flops(counting_config(config), target, verdict.batch_size)
    model_flops = flops
    if training and config.model.backbone.remat != "none":
        model_flops = _lowered_flops(counting_config(config, recompute=False), target, verdict.batch_size)
    return dataclasses.replace(verdict, flops=flops, model_flops=model_flops)


def _lowered_flops(config, target: Target, batch_size: int) -> float | None:
    program = build(config, target.devices, batch_size)
    return program_flops(program.function.lower(*program.args))


def at_ceiling(found: int | None, tried: list[Verdict]) -> bool:
    """Whether the search stopped at MAX_BATCH rather than at a batch that does not fit."""
    return found is not None and not any(not v.fits and v.batch_size > found for v in tried)


def mfu(verdict: Verdict, target: Target) -> float | None:
    """The model's FLOPs per device over the compiler's own estimate of its time, as a fraction of the chip's
    peak: an upper bound on its model FLOPs utilisation. TPU only (GPU compiles give no estimate), and not with a
    fused kernel, whose time the estimate does not know."""
    peak = target.peak_flops.get("bfloat16")  # TPU matmuls run on the bfloat16 MXUs at the default precision
    if (target.platform != "tpu" or uses_fused_kernel(verdict) or not verdict.model_flops
            or not verdict.estimated_seconds or not peak):
        return None
    return verdict.model_flops / verdict.devices / verdict.estimated_seconds / peak


def roofline_mfu(verdict: Verdict, target: Target) -> float | None:
    """The model's FLOPs per device (recomputation not counted) over the roofline estimate, as a fraction of the
    chip's peak for its compute dtype: an upper bound on its MFU, on every platform and with the fused kernels
    costed."""
    dtype = "float32" if verdict.compute_dtype == "float32" and "float32" in target.peak_flops else "bfloat16"
    if not verdict.model_flops or not verdict.roofline_seconds:
        return None
    return verdict.model_flops / verdict.devices / verdict.roofline_seconds / target.peak_flops[dtype]


def breakdown_lines(verdict: Verdict) -> str:
    """The roofline estimate by category, with shares, and its ten costliest instructions with what they are in
    the model."""
    if not verdict.breakdown:
        return "  (no breakdown: the program did not compile)"
    total = verdict.roofline_seconds
    lines = [f"  roofline {_ms(total)}: " + ", ".join(
        f"{category} {_ms(seconds)} ({seconds / total:.0%})" for category, seconds in verdict.breakdown.items())]
    lines += [f"  {_ms(c['seconds']):>12}  {c['category']:<20} x{c['runs']:<4} {c['name']}  {c['op_name']}"
              for c in verdict.costliest]
    return "\n".join(lines)


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.4g} ms"


def uses_fused_kernel(verdict: Verdict) -> bool:
    """Whether the program holds a fused attention kernel: one found in the compiled program, or one set explicitly
    (a program that ran out of memory has no compiled text to look in)."""
    return bool(verdict.fused_calls) or verdict.attention in FUSED_KERNEL_PLATFORM


COLUMNS = ("program", "target", "batch", "dtype", "attention", "args GiB", "temp GiB", "total GiB", "usable GiB",
           "fits", "TFLOP/step", "model TFLOP", "est. s", "MFU bound", "roofline s", "roofline MFU", "compile s")


def header() -> str:
    return " | ".join(COLUMNS)


def table_row(config_name: str, v: Verdict, target: Target) -> str:
    def gib(x):
        return "-" if x is None else f"{x / GIB:.2f}"

    bound, roof = mfu(v, target), roofline_mfu(v, target)
    cells = (f"{config_name} {v.program}", v.target, str(v.batch_size), v.compute_dtype,
             v.attention + (f" [{', '.join(v.fused_calls)}]" if v.fused_calls else ""),
             gib(v.argument_bytes), gib(v.temp_bytes), gib(v.total_bytes), gib(v.usable_bytes),
             "yes" if v.fits else ("no (compiler)" if v.message else "no"),
             "-" if v.flops is None else f"{v.flops / 1e12:.2f}",
             "-" if v.model_flops is None else f"{v.model_flops / 1e12:.2f}",
             "-" if v.estimated_seconds is None else f"{v.estimated_seconds:.3f}",
             "-" if bound is None else f"{bound:.0%}",
             "-" if v.roofline_seconds is None else f"{v.roofline_seconds:.3f}",
             "-" if roof is None else f"{roof:.0%}", f"{v.compile_seconds:.0f}")
    return " | ".join(cells)


def machine() -> dict:
    versions = {}
    for package in ("jax", "jaxlib", "libtpu", "jax-cuda12-plugin", "nvidia-cudnn-cu12"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            pass
    return {"host": platform.node(), "processor": _processor(), "cpus": _cpus(), "python": platform.python_version(),
            "versions": versions, "backend": jax.default_backend()}


def _processor() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def check_json_destination(path: str) -> None:
    """--json must name a file that can be written (checked before the compiles, which take minutes at full
    size): locally or in a bucket."""
    try:
        target = location(path, "--json")
    except LocationError as error:
        raise ValueError(str(error)) from None
    if is_bucket(target):
        return
    if target.is_dir():
        raise ValueError(f"--json {path}: is a directory; name a file, e.g. {target / 'plan.json'}")
    existing = next(folder for folder in target.absolute().parents if folder.exists())
    if not existing.is_dir():
        raise ValueError(f"--json {path}: {existing} is a file, not a folder")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=target.parent).close()
    except OSError as error:
        raise ValueError(f"--json {path}: cannot write in {target.parent} ({error.strerror or error})") from None


def write_json(path: str, result: dict) -> None:
    """Whole or not at all (`locations.atomic_write`)."""
    atomic_write(location(path, "--json"), lambda f: f.write((json.dumps(result, indent=2) + "\n").encode()))
    _say(f"wrote {path}")


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)
