"""The place index's command line: `python -m unipr3d_jax.place_index build|query` (installed as unipr3d-search)."""

from __future__ import annotations

import argparse
import math
import sys

from unipr3d_jax.cli import (add_attention, add_batch_size, add_compile_cache, add_image_size, exit_at_once,
                             location_argument, positive_float, positive_int)
from unipr3d_jax.data.pipelines import InputStalled
from unipr3d_jax.retrieval.approximate import INDEX_KINDS, IndexSettings

DEFAULT_STALL_TIMEOUT = 600.0  # seconds, as eval.py's config.stall_timeout


def _join_processes(args) -> None:
    """jax.distributed over the processes the flags name (nothing for one)."""
    from ml_collections import ConfigDict

    from unipr3d_jax.sharding import DISTRIBUTED_DEFAULTS, check_coordinator_address, initialize_distributed

    if args.num_processes == 1:
        return
    if not args.coordinator_address or not 0 <= args.process_id < args.num_processes:
        raise ValueError(f"--num-processes {args.num_processes}: needs --coordinator-address host:port and a "
                         f"--process-id in 0..{args.num_processes - 1} (got {args.coordinator_address!r}, "
                         f"{args.process_id})")
    check_coordinator_address(args.coordinator_address, "--coordinator-address")
    initialize_distributed(ConfigDict(dict(DISTRIBUTED_DEFAULTS, enabled=True, num_processes=args.num_processes,
                                           coordinator_address=args.coordinator_address, process_id=args.process_id)))


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected seconds >= 0 (0: wait for ever), got {text!r}")
    return value


def _parser() -> argparse.ArgumentParser:
    from unipr3d_jax import place_index

    parser = argparse.ArgumentParser(prog="python -m unipr3d_jax.place_index",
                                     description=place_index.__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name in ("build", "query"):
        sub = commands.add_parser(name)
        sub.add_argument("--images", required=True, type=location_argument,
                         help="folder of images (ordered by name) or a video")
        sub.add_argument("--index", required=True, type=location_argument, help="index directory")
        sub.add_argument("--positions", help="CSV name,x,y (metres) or name,lat,lon (degrees) per image name; "
                         "default: the UTM of \"@\"-format file names, when every image has one")
        sub.add_argument("--video-stride", type=positive_int, default=10, help="keep every n-th video frame")
        add_batch_size(sub, 8)
        add_attention(sub)
        add_compile_cache(sub)
        sub.add_argument("--stall-timeout", type=_seconds, default=DEFAULT_STALL_TIMEOUT, metavar="SECONDS",
                         help="stop, naming why, when a batch of images takes longer than this to read (a hung "
                         f"network mount, say); 0: wait for ever (default {DEFAULT_STALL_TIMEOUT:g})")
        if name == "build":
            sub.add_argument("--checkpoint", required=True)
            sub.add_argument("--sequence-length", type=positive_int, default=1)
            add_image_size(sub, (392, 518))
            compact = sub.add_argument_group("compact descriptors (first build only; the index keeps them)")
            compact.add_argument("--projection", type=location_argument,
                                 help="a fitted projection file (eval.py writes them) to apply")
            compact.add_argument("--projection-dim", type=positive_int, default=0,
                                 help="fit PCA to this many dimensions on the first build's descriptors")
            compact.add_argument("--whiten", action="store_true", help="whiten the fitted PCA")
            approximate = sub.add_argument_group("approximate index (default: the index's own, or exact search)")
            approximate.add_argument("--index-kind", choices=INDEX_KINDS)
            defaults = IndexSettings()
            for key in ("nlist", "pq_m", "pq_bits", "hnsw_m"):
                approximate.add_argument(f"--{key.replace('_', '-')}", type=positive_int,
                                         default=getattr(defaults, key))
        else:
            sub.add_argument("--checkpoint", help="default: the one the index was built with")
            sub.add_argument("--top-k", type=positive_int, default=5)
            sub.add_argument("--nprobe", type=positive_int, help="IVF cells visited (default: the build's)")
            sub.add_argument("--ef-search", type=positive_int, help="HNSW candidates kept (default: the build's)")
            sub.add_argument("--visualize", type=location_argument, help="folder for one image grid per query")
            sub.add_argument("--radius", type=positive_float, default=25.0, help="metres for a green border")
        several = sub.add_argument_group("several processes (one command each, over one shared index folder)")
        several.add_argument("--num-processes", type=positive_int, default=1)
        several.add_argument("--process-id", type=int, default=0, help="this process's number, 0 to N - 1")
        several.add_argument("--coordinator-address", default="", help="host:port of process 0 (jax.distributed)")
    return parser


def main(argv=None) -> int:
    from unipr3d_jax import compile_cache
    from unipr3d_jax.place_index.build import build
    from unipr3d_jax.place_index.query import query

    args = _parser().parse_args(argv)
    try:
        _join_processes(args)
        compile_cache.enable(args.compile_cache, "--compile-cache")
        return build(args) if args.command == "build" else query(args)
    except InputStalled as error:  # a read that never returns holds a thread the process would wait for
        exit_at_once(str(error))
    except (ValueError, OSError) as error:  # DatasetError included: bad images, positions, videos or indexes
        print(f"error: {error}", file=sys.stderr)
        return 1
