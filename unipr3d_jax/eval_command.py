"""Recall@k of a UniPR-3D model (or of precomputed descriptors) on the standard place-recognition benchmarks.

    python eval.py --config configs/eval.py:msls_val,nordland --config.checkpoint=converted/unipr3d \
        --config.data_root=/data --config.workdir=runs/eval
    python eval.py --config configs/eval.py:folders --config.database_folder=mine/database \
        --config.queries_folder=mine/queries --config.positive_radius=25 --config.checkpoint=...
    unipr3d-eval ...                 # the same, installed as a console script

The `--config` file defaults to the recipe `eval` (configs/eval.py, shipped in the package); any packaged recipe
can be named instead of a path, e.g. `--config eval:nordland`.

Every device describes the items; with --config.distributed.enabled=True (on every host, as for train.py) every
process encodes its share and keeps its own database rows, searches them, and process 0 merges the lists and writes
the results.
"""

from __future__ import annotations

import sys
import time

import jax
import numpy as np
from absl import app
from ml_collections import config_flags

from unipr3d_jax import compile_cache
from unipr3d_jax.cli import exit_at_once, run_config_command
from unipr3d_jax.data.pipelines import InputStalled
from unipr3d_jax.data import vg_format
from unipr3d_jax.data.registry import SEQUENCE_DATASETS, load_dataset
from unipr3d_jax.eval_settings import OWN_FOLDERS, check_config, dataset_names, search_settings
from unipr3d_jax.evaluation import (
    evaluate_places,
    format_table,
    save_results,
    score,
    write_challenge_submission,
    write_prediction_images,
)
from unipr3d_jax.inference import Describer
from unipr3d_jax.locations import atomic_write, local_file, location
from unipr3d_jax.provenance import content_digest, weights_fingerprint
from unipr3d_jax.retrieval.projection import ProjectionSettings, load_projection
from unipr3d_jax.sharding import initialize_distributed

DEFAULT_CONFIG = "eval"  # the packaged configs/eval.py
# No default here: config_flags would read the command line at import. console_main adds the default recipe.
_CONFIG = config_flags.DEFINE_config_file("config", None, f"evaluation settings (default {DEFAULT_CONFIG})")


def _runs(config):
    """(result name, dataset name, sequence length) for every evaluation to run."""
    for name in dataset_names(config):
        lengths = tuple(config.sequence_lengths) if name in SEQUENCE_DATASETS and config.sequence_lengths else (
            config.sequence_length,)
        for length in lengths:
            yield (f"{name}@{length}" if len(lengths) > 1 else name), name, length


def _places(config, name: str, length: int):
    if name == OWN_FOLDERS:
        return vg_format.own_folders(config.database_folder, config.queries_folder, config.positive_radius)
    return load_dataset(name, config.data_root, length)


def _describer(config):
    """(the Describer of the config's model and projection, what its descriptors depend on: `_resume_settings`)."""
    if not config.checkpoint:
        raise ValueError("set --config.checkpoint (a converted directory or a reference checkpoint), or "
                         "--config.descriptors")
    from unipr3d_jax import load_unipr3d

    model, variables = load_unipr3d(config.checkpoint, stored_lora=config.stored_lora,
                                    compute_dtype=config.compute_dtype or None,
                                    attention_implementation=config.attention_implementation or None)
    # A fitted projection file is applied as the descriptors come out: the stores hold compact descriptors.
    projection = load_projection(config.projection.file) if config.projection.file else None
    describer = Describer(model, variables, batch_size=config.batch_size, workers=config.workers,
                          read_ahead=config.read_ahead, stall_timeout=config.stall_timeout, projection=projection)
    return describer, _resume_settings(config, variables)


def _resume_settings(config, variables) -> dict:
    """What the stored descriptors of every pass depend on besides its items: a rerun with the same workdir
    continues them only if these match. The model and the projection are recorded by content, not by path."""
    return {"model_weights_sha256": weights_fingerprint(variables), "stored_lora": config.stored_lora,
            "compute_dtype": config.compute_dtype, "attention_implementation": config.attention_implementation,
            "image_size": list(config.image_size),
            "batch_size": config.batch_size,
            "projection_file_sha256": content_digest(config.projection.file) if config.projection.file else None}


def run(config) -> dict:
    """The evaluations of `config`; their metrics on process 0 (other processes return an empty dict)."""
    initialize_distributed(config.distributed)
    compile_cache.enable(config.compile_cache, "config.compile_cache")
    workdir = location(config.workdir, "config.workdir")
    lead = jax.process_index() == 0
    if lead:
        workdir.mkdir(parents=True, exist_ok=True)
    runs = list(_runs(config))
    if config.descriptors:
        if len(runs) != 1:
            raise ValueError("--config.descriptors scores one dataset at a time")
        with local_file(location(config.descriptors, "config.descriptors")) as local, np.load(local) as given:
            precomputed = {"database": given["database"], "queries": given["queries"]}
    else:
        describer, resume_settings = _describer(config)
    ks, top_k = tuple(config.ks), max(config.top_k, *config.ks)
    search, projection = search_settings(config)
    results, not_drawn = {}, []
    for result_name, name, length in runs:
        start = time.perf_counter()
        places = _places(config, name, length)
        if config.descriptors:
            outcome = score(places, precomputed["database"], precomputed["queries"], ks, top_k, search, projection,
                            workdir / result_name)
        else:
            outcome = evaluate_places(describer, places, tuple(config.image_size), ks, top_k, search,
                                      ProjectionSettings() if config.projection.file else projection,
                                      workdir / result_name, np.dtype(config.store_dtype),
                                      dict(resume_settings, dataset=name, sequence_length=length), config.resume,
                                      {"rounded_batch_size": describer.batch_size})
        if not lead:
            continue
        atomic_write(workdir / f"{result_name}_predictions.npz", lambda f: np.savez(
            f, predictions=outcome["predictions"], distances=outcome["distances"]))
        if name == "msls_challenge":
            write_challenge_submission(workdir / "msls_challenge_submission.txt", places, outcome["predictions"])
        results[result_name] = dict(outcome["metrics"], seconds=time.perf_counter() - start)
        if config.projection.file:
            results[result_name]["projection_file"] = str(config.projection.file)
        save_results(workdir, results)  # after every dataset, so a long run keeps what it has
        if config.save_predictions:  # pictures of the results: a failure here loses none of them
            try:
                write_prediction_images(workdir / f"{result_name}_predictions", places,
                                        outcome["predictions"][:, :max(ks)], config.save_predictions,
                                        config.save_only_wrong)
            except (ValueError, OSError) as error:
                not_drawn.append(f"{result_name}: {error}")
    if lead:
        print(format_table(results, ks))
    if not_drawn:
        raise OSError(f"the prediction images were not drawn (the results are saved in {workdir / 'results.json'}): "
                      + "; ".join(not_drawn))
    return results


def main(argv) -> int:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    try:
        check_config(_CONFIG.value)
        run(_CONFIG.value)
    except InputStalled as error:  # a stuck reader thread would keep the process from exiting
        exit_at_once(str(error))
    except (ValueError, OSError) as error:  # bad settings, datasets, checkpoints or descriptors; unreadable files
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


def console_main() -> None:
    run_config_command(main, __doc__, DEFAULT_CONFIG)
