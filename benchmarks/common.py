"""What every benchmark shares: the machine's description, a printed table and a JSON record."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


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
