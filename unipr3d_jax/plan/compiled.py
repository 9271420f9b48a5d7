"""Compiling one program for a target and reading the compiler's verdict: memory per device against the device's,
FLOPs, and on TPU the compiler's own estimate of the step time; the largest batch that fits, by compiling."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import re
import time
from fractions import Fraction

import jax

from unipr3d_jax.plan import roofline
from unipr3d_jax.plan.programs import Program, build, is_training_config
from unipr3d_jax.plan.targets import Target

# What XLA's TPU compiler says when a program does not fit the chip's memory.
_OUT_OF_MEMORY = re.compile(r"RESOURCE_EXHAUSTED|Ran out of memory|exceeds .*memory", re.IGNORECASE)
MAX_BATCH = 4096  # --find-batch stops doubling here


class ProgramDoesNotCompile(RuntimeError):
    """The compiler refused a program for a reason other than memory; the message names program and target."""


@dataclasses.dataclass(frozen=True)
class Verdict:
    program: str
    target: str
    devices: int
    batch_size: int
    images_per_batch: int
    compute_dtype: str
    attention: str
    compile_seconds: float
    fits: bool
    argument_bytes: int | None = None  # per device
    output_bytes: int | None = None
    alias_bytes: int | None = None
    temp_bytes: int | None = None
    total_bytes: int | None = None  # arguments + outputs - donated + temporaries + code
    usable_bytes: int = 0
    flops: float | None = None  # one run of the program, all devices (`program_flops`)
    model_flops: float | None = None  # the same without recomputation (`report.counted`)
    estimated_seconds: float | None = None  # TPU: the compiler's own estimate of one run of the program
    roofline_seconds: float | None = None  # `roofline.estimate` of one run: every instruction, every kernel costed
    breakdown: dict | None = None  # the roofline's seconds by category (roofline.CATEGORIES), adding up to it
    costliest: tuple[dict, ...] = ()  # its ten costliest instructions: name, category, seconds, runs, op_name
    fused_calls: tuple[str, ...] = ()  # the cuDNN / splash custom calls in the compiled program
    message: str = ""  # the compiler's words when it does not fit


def compile_for(target: Target, program: Program) -> Verdict:
    """Compiles `program` for `target`. Not fitting (the TPU compiler's RESOURCE_EXHAUSTED, or more bytes than the
    device gives a GPU run) is a verdict; any other refusal raises ProgramDoesNotCompile with the compiler's
    message."""
    base = dict(program=program.name, target=target.name, devices=target.count, batch_size=program.batch_size,
                images_per_batch=program.images_per_batch, compute_dtype=program.compute_dtype,
                attention=program.attention, usable_bytes=target.usable_bytes)
    start, lowered = time.perf_counter(), None
    try:
        lowered = program.function.lower(*program.args)
        with not_kept():
            compiled = lowered.compile(dict(target.compiler_options))
    except Exception as error:  # XlaRuntimeError, or JAX's own refusals while lowering
        seconds = time.perf_counter() - start
        text = str(error)
        if lowered is not None and _OUT_OF_MEMORY.search(text):
            return Verdict(**base, compile_seconds=seconds, fits=False, flops=program_flops(lowered),
                           message=_compiler_lines(text))
        raise ProgramDoesNotCompile(f"{program.name} does not compile for {target.name}: "
                                    f"{type(error).__name__}: {_compiler_lines(text)}") from None
    seconds = time.perf_counter() - start
    memory = compiled.memory_analysis()
    total = (memory.argument_size_in_bytes + memory.output_size_in_bytes - memory.alias_size_in_bytes
             + memory.temp_size_in_bytes + memory.generated_code_size_in_bytes)
    estimate = (compiled.cost_analysis() or {}).get("optimal_seconds")  # TPU only
    if estimate is not None and not estimate > 0:  # libtpu answers negative times for some full-size programs
        estimate = None
    text = compiled.as_text()
    costs = roofline.estimate(text, roofline.chip(target))
    return Verdict(**base, compile_seconds=seconds, fits=total <= target.usable_bytes,
                   argument_bytes=memory.argument_size_in_bytes, output_bytes=memory.output_size_in_bytes,
                   alias_bytes=memory.alias_size_in_bytes, temp_bytes=memory.temp_size_in_bytes, total_bytes=total,
                   flops=program_flops(lowered), estimated_seconds=estimate,
                   roofline_seconds=sum(c.seconds for c in costs), breakdown=roofline.breakdown(costs),
                   costliest=tuple(dict(name=c.name, category=c.category, seconds=c.seconds, runs=c.runs,
                                        op_name=c.op_name) for c in roofline.costliest(costs)),
                   fused_calls=fused_calls(text))


@contextlib.contextmanager
def not_kept():
    """No entry in JAX's persistent compilation cache (JAX_COMPILATION_CACHE_DIR, a run's config.compile_cache):
    a program compiled for compile-only devices cannot be read back from it (the read fails and warns), so writing
    one would only fill the disk."""
    previous = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float("inf"))
    try:
        yield
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", previous)


def program_flops(lowered) -> float | None:
    """XLA's count of the floating-point operations of one run of a lowered program, over all devices: its cost
    analysis of the program before partitioning, on the CPU client (compile-only clients have none). A fused
    attention kernel is a custom call that counts nothing: `report.plan` counts such programs with XLA's attention.
    None where this JAX has no such analysis."""
    try:
        from jax._src.lib import _jax  # no public API analyses a lowered program on another backend

        analysis = _jax.hlo_module_cost_analysis(jax.devices("cpu")[0].client,
                                                 lowered._lowering.hlo().as_hlo_module())
    except (ImportError, AttributeError):
        return None
    return analysis.get("flops")


FUSED_CALL = re.compile(r'custom_call_target="([^"]*fmha[^"]*)"|%(splash_mha_[a-z_]+)', re.IGNORECASE)


def fused_calls(hlo_text: str) -> tuple[str, ...]:
    """The distinct fused-attention custom calls of a compiled program (cuDNN's fMHA, Pallas's splash kernels)."""
    found = {a or b for a, b in FUSED_CALL.findall(hlo_text)}
    return tuple(sorted({re.sub(r"\.\d+$", "", name) for name in found}))


def find_batch(config, target: Target, start: int, on_verdict=None,
               known: tuple[Verdict, ...] = ()) -> tuple[int | None, list[Verdict]]:
    """The largest batch (a multiple of the data axis) whose program fits, by compiling; `known` verdicts are not
    compiled again. Memory grows about linearly with the batch, so each next batch tried is where the least-squares
    line through the measured ones meets the usable memory (a doubling or halving until two are measured, the middle
    of the bracket where the line says nothing), kept strictly inside the bracket of the largest batch that fits
    and the smallest that does not: a few compiles when memory is linear, a bisection's count at worst.
    (The largest, or None if even the smallest batch does not fit; the verdicts.)"""
    step = _batch_step(config, target)
    verdicts: dict[int, Verdict] = {v.batch_size: v for v in known}

    def compile_batch(batch: int) -> None:
        verdicts[batch] = compile_for(target, build(config, target.devices, batch))
        if on_verdict:
            on_verdict(verdicts[batch])

    if not verdicts:
        compile_batch(max(step, start // step * step))
    while True:
        fitting = [b for b, v in verdicts.items() if v.fits]
        low = max(fitting, default=None)
        high = min((b for b, v in verdicts.items() if not v.fits and (low is None or b > low)), default=None)
        if high == step or (low is not None and (high is not None and high - low <= step or
                                                  high is None and low + step > MAX_BATCH)):
            return low, list(verdicts.values())
        compile_batch(_next_batch(verdicts, low, high, step, target.usable_bytes))


def _next_batch(verdicts: dict, low: int | None, high: int | None, step: int, usable: int) -> int:
    """The batch to compile next inside the bracket (low, high): the linear estimate, else double, halve or split."""
    lowest, highest = (low or 0) + step, (high - step if high is not None else MAX_BATCH // step * step)
    measured = [(b, v.total_bytes) for b, v in verdicts.items() if v.total_bytes is not None]
    guess = _line_meets(measured, usable) if len(measured) >= 2 else None
    if guess is None:
        guess = low * 2 if high is None else (high // 2 if low is None else (low + high) // 2)
    return min(max(guess // step * step, lowest), highest)


def _line_meets(measured: list[tuple[int, int]], usable: int) -> int | None:
    """The whole batch at which the least-squares line through the (batch, bytes) points reaches `usable` bytes, or
    None where the line does not rise. In exact arithmetic: a float fit of points on an exact line puts the crossing
    a rounding either side of a whole batch, depending on the CPU."""
    n = len(measured)
    sum_b, sum_y = sum(b for b, _ in measured), sum(y for _, y in measured)
    sum_bb, sum_by = sum(b * b for b, _ in measured), sum(b * y for b, y in measured)
    slope = Fraction(n * sum_by - sum_b * sum_y, n * sum_bb - sum_b * sum_b)  # the batches differ: never 0 / 0
    if slope <= 0:
        return None
    intercept = (sum_y - slope * sum_b) / n
    return math.floor((usable - intercept) / slope)


def _batch_step(config, target: Target) -> int:
    """Batches are whole rows of the data axis."""
    if is_training_config(config):
        return (config.mesh.devices or target.count) // config.mesh.model
    return target.count


def _compiler_lines(text: str, limit: int = 6) -> str:
    """The compiler's message without JAX's traceback boilerplate: its first lines."""
    lines = [line for line in text.strip().splitlines() if line.strip() and not line.startswith("----")]
    return " | ".join(lines[:limit])
