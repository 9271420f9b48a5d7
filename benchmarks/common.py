"""What every benchmark shares: the machine's description, a printed table and a JSON record."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

RESULTS = Path(os.environ.get("BENCHMARK_RESULTS", Path(__file__).parent / "results"))


def machine() -> dict:
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    device = jax.devices()[0]
    return {"cpu": cpu, "cpu_cores": os.cpu_count(), "platform": device.platform, "device": device.device_kind,
            "device_count": jax.device_count(), "jax": jax.__version__, "python": platform.python_version()}


def time_compiled(fn, args: tuple, repeats: int):
    """(compiled, compile seconds, per-call seconds) of jax.jit(fn) on args: compile timed apart, one warm-up
    call, then `repeats` timed calls."""
    import time

    import jax

    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return compiled, compile_s, times


# Dense peak TFLOP/s per device kind (vendor data sheets, SXM parts, no sparsity), by compute dtype.
PEAK_TFLOPS = {
    "H100": {"bfloat16": 989.0, "float32": 67.0},
    "H200": {"bfloat16": 989.0, "float32": 67.0},
    "A100": {"bfloat16": 312.0, "float32": 19.5},
    "TPU v5 lite": {"bfloat16": 197.0, "float32": 197.0 / 4},
    "TPU v4": {"bfloat16": 275.0, "float32": 275.0 / 4},
}


def peak_tflops(dtype: str) -> float | None:
    """The device's dense peak for dtype, or None when it is not in PEAK_TFLOPS (CPUs among them)."""
    import jax

    kind = jax.devices()[0].device_kind
    return next((peaks[dtype] for name, peaks in PEAK_TFLOPS.items() if name.lower() in kind.lower()), None)


def cost_and_memory(compiled, seconds: float, dtype: str) -> dict:
    """XLA's FLOP count, model FLOP utilisation against the device's peak, and peak memory: XLA's own estimate
    (arguments + outputs + temporaries) and, where the device reports it, its allocator's peak."""
    import jax

    cost = compiled.cost_analysis() if hasattr(compiled, "cost_analysis") else None
    cost = cost[0] if isinstance(cost, list) else cost
    flops = (cost or {}).get("flops")
    peak = peak_tflops(dtype)
    memory = compiled.memory_analysis()
    xla_bytes = None if memory is None else (memory.argument_size_in_bytes + memory.output_size_in_bytes
                                             + memory.temp_size_in_bytes)
    stats = jax.devices()[0].memory_stats() or {}
    roofline_s = roofline_seconds(compiled)
    return {"tflop": flops / 1e12 if flops else None,
            "tflop_per_s": flops / seconds / 1e12 if flops else None,
            "mfu": flops / seconds / (peak * 1e12) if flops and peak else None,
            "roofline_ms": roofline_s * 1e3 if roofline_s else None,
            "measured_over_roofline": seconds / roofline_s if roofline_s else None,
            "xla_memory_gib": xla_bytes / 2**30 if xla_bytes is not None else None,
            "device_peak_gib": stats["peak_bytes_in_use"] / 2**30 if "peak_bytes_in_use" in stats else None}


def roofline_seconds(compiled) -> float | None:
    """The planner's roofline estimate of one run of `compiled` (`unipr3d_jax.plan.roofline`) at the rates
    targets.json gives this device's kind, or None for a kind it does not list: beside a measured time, the first
    run on a device calibrates the planner's estimates."""
    import jax

    from unipr3d_jax.plan import roofline
    from unipr3d_jax.plan.targets import rates_of_device

    rates = rates_of_device(jax.devices()[0].device_kind)
    return None if rates is None else sum(c.seconds for c in roofline.estimate(compiled.as_text(), rates[1]))


def report(name: str, rows: list[dict], columns: list[str]) -> Path:
    info = machine()
    print(f"# {name} on {info['device']} ({info['platform']}), {info['cpu']}, {info['cpu_cores']} cores, "
          f"jax {info['jax']}")
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns]
    print(" | ".join(c.ljust(w) for c, w in zip(columns, widths)))
    print("-|-".join("-" * w for w in widths))
    for row in rows:
        print(" | ".join(_fmt(row.get(c)).ljust(w) for c, w in zip(columns, widths)))
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({"machine": info, "results": rows}, indent=2) + "\n")
    print(f"wrote {path}")
    return path


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "" if value is None else str(value)
