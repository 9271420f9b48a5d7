"""What LoRA dropout's random numbers cost: how many one micro-batch draws (counted in the train step's program, at
the recipe's full size and for the tiny model), the FLOPs of that step per number, and on this machine the tiny
step's time with dropout on and off, with JAX's default PRNG (threefry) and with XLA's RngBitGenerator ("rbg").

    python benchmarks/dropout_rng.py

The full-size step is only traced (no weights, no compile); the tiny one runs. Writes results/dropout_rng.json.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")  # this CPU, not an installed accelerator plugin's start-up check

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.extend.core import jaxprs_in_params  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from common import report  # noqa: E402

from unipr3d_jax.config_files import load_config_file  # noqa: E402
from unipr3d_jax.plan.compiled import program_flops  # noqa: E402
from unipr3d_jax.plan.programs import build  # noqa: E402

REPO = Path(__file__).parent.parent


def random_numbers(jaxpr) -> int:
    """Random words the program draws: the outputs of its `random_bits` equations (whatever the PRNG), inner
    jaxprs included."""
    total = 0
    for equation in jaxpr.eqns:
        if equation.primitive.name == "random_bits":
            total += math.prod(equation.outvars[0].aval.shape)
        for inner in jaxprs_in_params(equation.params):
            total += random_numbers(inner)
    return total


def _step(spec: str, changes: dict, batch: int | None, devices):
    config = load_config_file(f"{REPO / 'configs' / spec}")
    config.update_from_flattened_dict(changes)
    return build(config, devices, batch)


def count(spec: str, changes: dict, batch: int | None) -> dict:
    """Random words and FLOPs of one step, with XLA's attention (blockwise attention's loop is counted once)."""
    program = _step(spec, dict(changes, **{"model.backbone.attention_implementation": "xla"}), batch,
                    jax.devices()[:1])
    jaxpr = jax.make_jaxpr(program.function)(*program.args).jaxpr
    numbers = random_numbers(jaxpr)
    flops = program_flops(program.function.lower(*program.args))
    return {"numbers": numbers, "tflop": flops / 1e12, "flop_per_number": flops / numbers if numbers else None}


def timed(spec: str, changes: dict, batch: int, repeats: int) -> float:
    """Median seconds of the compiled step on random inputs of its shapes (the state donated and passed on)."""
    program = _step(spec, changes, batch, jax.devices()[:1])
    rng = np.random.default_rng(0)

    def concrete(x):
        if jnp.issubdtype(x.dtype, jnp.floating):
            return jax.device_put(rng.normal(size=x.shape).astype(x.dtype) * 0.02, x.sharding)
        return jax.device_put(np.zeros(x.shape, x.dtype), x.sharding)

    state, batch_arrays = jax.tree.map(concrete, program.args)
    batch_arrays = dict(batch_arrays, images=jax.device_put(
        rng.integers(0, 256, size=batch_arrays["images"].shape).astype(batch_arrays["images"].dtype),
        batch_arrays["images"].sharding))
    compiled = program.function.lower(state, batch_arrays).compile()
    state, metrics = compiled(state, batch_arrays)
    jax.block_until_ready(metrics)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        state, metrics = compiled(state, batch_arrays)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rows = [dict(step="seq5 full size, batch 3", **count("seq5.py", {}, None))]
    tiny = {"model.backbone.compute_dtype": "float32"}
    rows.append(dict(step="seq5:tiny, batch 2", **count("seq5.py:tiny", tiny, 2)))
    base = None
    for label, impl, dropout in (("dropout 0.1, threefry", "threefry2x32", 0.1), ("no dropout", "threefry2x32", 0.0),
                                 ("dropout 0.1, rbg", "rbg", 0.1)):
        with jax.default_prng_impl(impl):
            seconds = timed("seq5.py:tiny", dict(tiny, **{"model.backbone.lora_dropout": dropout}), 2, args.repeats)
        base = base or seconds
        rows.append({"step": f"seq5:tiny, batch 2, {label}", "step_s": seconds, "relative": seconds / base})
    report("dropout_rng", rows, ["step", "numbers", "tflop", "flop_per_number", "step_s", "relative"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
