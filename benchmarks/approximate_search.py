"""Compact descriptors and approximate indexes against exact search over full descriptors: recall, bytes per
database image, build time and query latency; and the database split over two processes against one process.

    make demo                                                  # the trained model and its world (runs/demo)
    python benchmarks/approximate_search.py --demo-workdir runs/demo --part recall
    python benchmarks/approximate_search.py --demo-workdir runs/demo --part scale --rows 100000 1000000
    python benchmarks/approximate_search.py --demo-workdir runs/demo --part sharded --rows 1000000

recall: descriptors of the demo's trained model (and of the untrained model it starts from) on the demo world's
MSLS val cities, single frames; PCA (plain; plain, then L2-normalised; whitened, then L2-normalised) fitted on the
world's training cities, which train the IVF quantizers too; each form searched exactly and through each index.
"vs exact" is the fraction of exact full-descriptor search's top k found.
scale: database rows drawn like the trained model's descriptors (each a real one's PCA coordinates plus Gaussian
noise of half each axis's spread, then L2-normalised), 1,000 queries drawn alike; faiss on the CPU; PCA to 256
(neither whitened nor normalised: the same metric on the kept axes) fitted on the first 100,000 rows.
sharded: the scale rows split as eval.py splits them (batches of 8, 4 rows to each process), two jax.distributed
processes each searching its own file; against one process searching the whole file.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import report

KS = (1, 5, 10)
REPO = Path(__file__).parent.parent


def _overlap(found: np.ndarray, exact: np.ndarray, k: int) -> float:
    """Mean fraction of the exact top k among the found top k."""
    return float(np.mean([len(set(f[:k]) & set(e[:k])) / k for f, e in zip(found, exact)]))


def _indexes(dim: int, rows: int, hnsw_max_rows: int = 10**9) -> list:
    """(label, settings) of the approximate indexes measured for `rows` database rows of `dim` values (HNSW up to
    `hnsw_max_rows`: its build is the slowest by far)."""
    from unipr3d_jax.retrieval.approximate import IndexSettings

    nlist = 8 if rows < 10_000 else 1024
    found = [("ivf_flat", IndexSettings(kind="ivf_flat", nlist=nlist, nprobe=max(1, nlist // 64) * 4))]
    for code_bytes in (64, 32, 16):
        if dim % code_bytes == 0 and code_bytes < dim:
            found.append((f"ivf_pq {code_bytes} B", IndexSettings(kind="ivf_pq", nlist=nlist, pq_m=code_bytes,
                                                                   nprobe=max(1, nlist // 64) * 4)))
    if rows <= hnsw_max_rows:
        found.append(("hnsw", IndexSettings(kind="hnsw", hnsw_m=32, ef_search=128)))
    return found


def _describe_world(model, variables, world: Path, size_hw, fit_cities=()):
    """(the val cities' places, database and query descriptors, descriptors of every image of `fit_cities`)."""
    from unipr3d_jax.data.msls import VAL_CITIES, msls_places
    from unipr3d_jax.data.pipelines import LoadFrames
    from unipr3d_jax.inference import Describer

    describer = Describer(model, variables, batch_size=16)
    val = msls_places(world / "msls", VAL_CITIES, length=1)
    load = LoadFrames(val.root, size_hw)
    sample = None
    if fit_cities:
        train = msls_places(world / "msls", fit_cities, length=1)
        sample = describer(list(train.database) + list(train.queries), LoadFrames(train.root, size_hw),
                           desc="fit set")
    return val, describer(val.database, load, desc="database"), describer(val.queries, load, desc="queries"), sample


def recall_part(demo: Path) -> None:
    import jax

    from unipr3d_jax import load_unipr3d
    from unipr3d_jax.config_files import load_config_file
    from unipr3d_jax.model import UniPR3D
    from unipr3d_jax.retrieval import recall_at_k, search
    from unipr3d_jax.retrieval.approximate import ApproximateIndex
    from unipr3d_jax.retrieval.projection import fit_projection, moments_of
    from unipr3d_jax.training.model_init import initial_model

    config = load_config_file("demo")
    size_hw = tuple(config.data.image_size)
    untrained_config, untrained = initial_model(config, jax.random.PRNGKey(config.seed + 1))
    models = {"untrained": (UniPR3D(untrained_config), untrained), "trained": load_unipr3d(demo / "train" / "model")}
    rows = []
    for label, (model, variables) in models.items():
        places, database, queries, sample = _describe_world(model, variables, demo / "world", size_hw,
                                                            tuple(config.data.cities))
        _, exact_full = search(queries, database, max(KS))
        moments = moments_of(sample)
        dims = [None] + [d for d in (4096, 1024, 256, 128, 64) if d < database.shape[1] and d < len(sample)]
        forms = [(None, False, False)] + [(d, w, n) for d in dims[1:] for w, n in ((False, False), (False, True),
                                                                                   (True, True))]
        for dim, whiten, normalize in forms:
            projection = None if dim is None else fit_projection(moments, dim, whiten=whiten, normalize=normalize)
            db, q, train = (database, queries, sample) if projection is None else (
                projection(database), projection(queries), projection(sample))
            for index_label, settings in [("exact", None)] + _indexes(db.shape[1], len(db)):
                if settings is None:
                    _, found = search(q, db, max(KS))
                    bytes_per_row = 4.0 * db.shape[1]
                else:
                    index = ApproximateIndex.build(db, settings, train=train)  # trained on the training cities
                    found, index_label = _search_visiting_enough(index, q, index_label)
                    bytes_per_row = index.bytes_per_row()
                recalls = recall_at_k(found, places.positives, KS)
                form = "full" if dim is None else ("pca whitened" if whiten else "pca") + (
                    ", normalised" if normalize else "")
                rows.append({"model": label, "dim": db.shape[1], "form": form,
                             "search": index_label, "bytes_per_row": bytes_per_row,
                             **{f"R@{k}": 100 * recalls[k] for k in KS},
                             **{f"vs_exact@{k}": _overlap(found, exact_full, k) for k in KS},
                             "database": len(db), "queries": len(q), "fit_samples": len(sample)})
    report("approximate_search_recall", rows, list(rows[0]))


def _search_visiting_enough(index, queries, label: str):
    """(neighbours, label): an IVF index whose cells near the queries hold fewer than k rows is searched again
    visiting twice the cells, and the label says how many it took."""
    from unipr3d_jax.retrieval.approximate import IVF_KINDS

    nprobe = index.settings.nprobe
    while True:
        try:
            found = index.search(queries, max(KS), nprobe=nprobe)[1]
        except ValueError:
            if index.settings.kind not in IVF_KINDS or nprobe >= index.settings.nlist:
                raise
            nprobe = min(2 * nprobe, index.settings.nlist)
            continue
        return found, label if index.settings.kind not in IVF_KINDS else f"{label}, nprobe {nprobe}"


def _drawn_like(real: np.ndarray, count: int, seed: int, chunk: int = 100_000) -> np.ndarray:
    """`count` rows like `real`: a random real row's PCA coordinates plus noise of half each axis's spread."""
    rng = np.random.default_rng(seed)
    mean = real.mean(axis=0)
    _, singular, axes = np.linalg.svd(real - mean, full_matrices=False)
    spread = singular / np.sqrt(len(real) - 1)
    coords = (real - mean) @ axes.T
    out = np.empty((count, real.shape[1]), np.float32)
    for start in range(0, count, chunk):
        n = min(chunk, count - start)
        picked = coords[rng.integers(len(real), size=n)] + 0.5 * spread * rng.normal(size=(n, len(spread)))
        rows = mean + picked @ axes
        out[start:start + n] = rows / np.linalg.norm(rows, axis=1, keepdims=True)
    return out


def _scale_data(demo: Path, count: int, work: Path):
    """(memory-mapped database of `count` rows, 1,000 queries), drawn from the trained model's database
    descriptors; cached under `work`."""
    path = work / f"drawn_{count}.npy"
    queries_path = work / "drawn_queries.npy"
    if not path.is_file():
        real = _trained_database(demo, work)
        np.save(path, _drawn_like(real, count, seed=count))
        np.save(queries_path, _drawn_like(real, 1000, seed=1))
    return np.load(path, mmap_mode="r"), np.load(queries_path)


def _trained_database(demo: Path, work: Path) -> np.ndarray:
    path = work / "trained_database.npy"
    if not path.is_file():
        from unipr3d_jax import load_unipr3d
        from unipr3d_jax.config_files import load_config_file

        config = load_config_file("demo")
        model, variables = load_unipr3d(demo / "train" / "model")
        _, database, _, _ = _describe_world(model, variables, demo / "world", tuple(config.data.image_size))
        np.save(path, database)
    return np.load(path)


def scale_part(demo: Path, counts, work: Path, hnsw_max_rows: int) -> None:
    from unipr3d_jax.retrieval import search
    from unipr3d_jax.retrieval.approximate import ApproximateIndex
    from unipr3d_jax.retrieval.projection import fit_projection, moments_of, project_rows

    rows = []
    for count in counts:
        database, queries = _scale_data(demo, count, work)
        start = time.perf_counter()
        _, exact = search(queries, database, max(KS), backend="faiss")
        exact_s = time.perf_counter() - start
        rows.append({"database": count, "dim": database.shape[1], "search": "exact (faiss)",
                     "bytes_per_row": 4.0 * database.shape[1], "build_s": 0.0,
                     "query_ms": 1000 * exact_s / len(queries), **{f"vs_exact@{k}": 1.0 for k in KS}})
        start = time.perf_counter()
        projection = fit_projection(moments_of(database[:100_000]), 256, normalize=False)
        projected = project_rows(database, projection)
        fit_s = time.perf_counter() - start
        start = time.perf_counter()
        _, found = search(projection(queries), projected, max(KS), backend="faiss")
        rows.append({"database": count, "dim": 256, "search": "exact (faiss)", "bytes_per_row": 4.0 * 256,
                     "build_s": fit_s, "query_ms": 1000 * (time.perf_counter() - start) / len(queries),
                     **{f"vs_exact@{k}": _overlap(found, exact, k) for k in KS}})
        for dim, (db, q) in ((database.shape[1], (database, queries)), (256, (projected, projection(queries)))):
            for label, settings in _indexes(dim, count, hnsw_max_rows):
                start = time.perf_counter()
                index = ApproximateIndex.build(db, settings)
                build_s = time.perf_counter() - start + (fit_s if dim == 256 else 0.0)
                start = time.perf_counter()
                found = index.search(q, max(KS))[1]
                rows.append({"database": count, "dim": dim, "search": label, "bytes_per_row": index.bytes_per_row(),
                             "build_s": build_s, "query_ms": 1000 * (time.perf_counter() - start) / len(q),
                             **{f"vs_exact@{k}": _overlap(found, exact, k) for k in KS}})
                print(rows[-1], flush=True)
    report("approximate_search_scale", rows, list(rows[0]))


def sharded_worker(work: Path, process: int, processes: int, address: str) -> None:
    """One process of the sharded run: searches its own part file, merges, and writes its peak memory."""
    import jax

    if processes > 1:
        jax.distributed.initialize(address, processes, process)
    from unipr3d_jax.retrieval.searcher import SearchSettings
    from unipr3d_jax.retrieval.sharded import DatabaseShard, search_shards

    rows = np.load(work / f"part-{process}-of-{processes}.npy", mmap_mode="r")
    indices = np.load(work / f"items-{process}-of-{processes}.npy")
    total = int(np.load(work / "total.npy"))
    queries = np.load(work / "drawn_queries.npy")
    start = time.perf_counter()
    shard = DatabaseShard(rows, indices, total, split=processes > 1)
    distances, found = search_shards(queries, shard, max(KS), SearchSettings(backend="faiss").searcher())
    seconds = time.perf_counter() - start
    if process == 0:
        np.savez(work / f"found-{processes}.npz", distances=distances, indices=found)
    (work / f"memory-{process}-of-{processes}.json").write_text(json.dumps({
        "peak_rss_mib": _peak_rss_mib(), "search_s": seconds,
        "rows": len(rows), "store_mib": os.path.getsize(work / f"part-{process}-of-{processes}.npy") / 2**20}))


def _peak_rss_mib() -> float:
    """This process's resident-memory high-water mark since it started (VmHWM; ru_maxrss would carry the parent's
    peak over the fork)."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024


def sharded_part(demo: Path, count: int, work: Path) -> None:
    from unipr3d_jax.retrieval.sharded import owned_items

    database, _ = _scale_data(demo, count, work)
    np.save(work / "total.npy", count)
    for processes in (1, 2):
        for p in range(processes):
            items = owned_items(count, 8, slice(8 // processes * p, 8 // processes * (p + 1)))
            np.save(work / f"items-{p}-of-{processes}.npy", items)
            np.save(work / f"part-{p}-of-{processes}.npy", database[items])
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1",
               JAX_CPU_COLLECTIVES_IMPLEMENTATION="gloo")
    rows = []
    for processes in (1, 2):
        address = f"localhost:{_free_port()}"
        workers = [subprocess.Popen([sys.executable, __file__, "--sharded-worker", str(work), str(p), str(processes),
                                     address], env=env) for p in range(processes)]
        assert all(w.wait() == 0 for w in workers)
        for p in range(processes):
            measured = json.loads((work / f"memory-{p}-of-{processes}.json").read_text())
            rows.append({"processes": processes, "process": p, "database": count, **measured})
    one, two = (np.load(work / f"found-{n}.npz") for n in (1, 2))
    differing = one["indices"] != two["indices"]
    other_sets = sum(set(a) != set(b) for a, b in zip(one["indices"], two["indices"]))
    for row in rows:  # rank by rank distances, and which slots name another row (ties within float32 rounding)
        row.update(differing_slots=int(differing.sum()), slots=int(differing.size), queries_with_other_sets=other_sets,
                   max_distance_difference=float(np.abs(one["distances"] - two["distances"]).max()))
    report("approximate_search_sharded", rows, list(rows[0]))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def main() -> None:
    if sys.argv[1:2] == ["--sharded-worker"]:
        work, process, processes, address = sys.argv[2:]
        sharded_worker(Path(work), int(process), int(processes), address)
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demo-workdir", type=Path, default=REPO / "runs" / "demo")
    parser.add_argument("--part", choices=("recall", "scale", "sharded"), required=True)
    parser.add_argument("--rows", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--hnsw-max-rows", type=int, default=100_000, help="scale: no HNSW over more rows")
    parser.add_argument("--work", type=Path, help="where drawn rows are kept between runs (default: a temporary one)")
    args = parser.parse_args()
    if not (args.demo_workdir / "train" / "model").is_dir():
        parser.error(f"{args.demo_workdir}/train/model: no trained demo model; run `make demo` (or "
                     "`python -m unipr3d_jax.demo --workdir ...`) first")
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if args.part == "recall":
            recall_part(args.demo_workdir)
        elif args.part == "scale":
            scale_part(args.demo_workdir, args.rows, work, args.hnsw_max_rows)
        else:
            sharded_part(args.demo_workdir, max(args.rows), work)


if __name__ == "__main__":
    main()
