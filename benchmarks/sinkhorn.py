"""The log-domain Sinkhorn as `lax.scan` (ours) against the same iterations unrolled by a Python loop.

    python benchmarks/sinkhorn.py --batch-size 4 --clusters 64 --tokens 5180 --iters 3 20
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).parent))
from common import report, time_compiled

from unipr3d_jax.optimal_transport import dustbin_marginals, log_sinkhorn


def unrolled_sinkhorn(log_a, log_b, scores, num_iters: int):
    """The reference's formulation: one traced copy of the update per iteration."""
    u, v = jnp.zeros_like(log_a), jnp.zeros_like(log_b)
    for _ in range(num_iters):
        u = log_a - jax.nn.logsumexp(scores + v[:, None, :], axis=2)
        v = log_b - jax.nn.logsumexp(scores + u[:, :, None], axis=1)
    return scores + u[:, :, None] + v[:, None, :]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--clusters", type=int, default=64)
    parser.add_argument("--tokens", type=int, default=5 * 28 * 37, help="default: 5 frames at 392x518")
    parser.add_argument("--iters", type=int, nargs="+", default=[3, 20])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    m, n = args.clusters + 1, args.tokens
    scores = jax.random.normal(jax.random.key(0), (args.batch_size, m, n)) * 3
    log_a, log_b = dustbin_marginals(args.clusters, jnp.full((args.batch_size,), n), n)
    rows = []
    for iters in args.iters:
        for name, solver in (("scan", lambda a, b, s, k=iters: log_sinkhorn(a, b, s, k)),
                             ("scan unroll=True", lambda a, b, s, k=iters: log_sinkhorn(a, b, s, k, unroll=True)),
                             ("python loop", lambda a, b, s, k=iters: unrolled_sinkhorn(a, b, s, k))):
            forward = lambda s, f=solver: f(log_a, log_b, s)  # noqa: E731
            backward = jax.grad(lambda s, f=solver: jnp.exp(f(log_a, log_b, s)).sum())
            for mode, fn in (("forward", forward), ("forward+backward", backward)):
                _, compile_s, times = time_compiled(fn, (scores,), args.repeats)
                latency = statistics.median(times)
                rows.append({"solver": name, "iters": iters, "mode": mode, "batch": args.batch_size, "rows": m,
                             "cols": n, "compile_s": compile_s, "latency_ms": latency * 1e3})
    report(f"sinkhorn_b{args.batch_size}_m{args.clusters}_n{n}", rows, list(rows[0]))


if __name__ == "__main__":
    main()
