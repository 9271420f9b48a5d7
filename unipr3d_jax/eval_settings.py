"""eval.py's settings checked before a model or a dataset is read (by eval.py and by the planner), and the search
settings they make."""

from __future__ import annotations

from unipr3d_jax.config import ATTENTION_IMPLEMENTATIONS
from unipr3d_jax.data.registry import DATASETS
from unipr3d_jax.locations import LocationError, is_bucket, location
from unipr3d_jax.retrieval import STORE_DTYPES
from unipr3d_jax.retrieval.approximate import IndexSettings
from unipr3d_jax.retrieval.projection import ProjectionSettings
from unipr3d_jax.retrieval.searcher import SearchSettings

OWN_FOLDERS = "folders"  # datasets=folders: config.database_folder and config.queries_folder


def dataset_names(config) -> list[str]:
    return [n.strip() for n in config.datasets.split(",") if n.strip()]


def search_settings(config) -> tuple[SearchSettings, ProjectionSettings]:
    return (SearchSettings(config.search_mode, config.search_backend, config.chunk_size,
                           IndexSettings(**config.index.to_dict())),
            ProjectionSettings(**config.projection.to_dict()))


# Read and written anywhere (a local path or gs://); the datasets' own folders are read from a local disk or a mount.
ANY_LOCATION = ("workdir", "checkpoint", "projection.file", "descriptors", "compile_cache")
LOCAL_FOLDERS = ("data_root", "database_folder", "queries_folder")


def _location_problems(config) -> list[str]:
    problems = []
    for key in ANY_LOCATION + LOCAL_FOLDERS:
        value = config
        for part in key.split("."):
            value = value[part]
        if not value or str(value).startswith("hf://"):
            continue
        try:
            found = location(value, f"config.{key}")
        except LocationError as error:
            problems.append(str(error))
            continue
        if key in LOCAL_FOLDERS and is_bucket(found):
            problems.append(f"config.{key}: {value}: a dataset folder is read from a local disk or a mount (Cloud "
                            "Storage FUSE: docs/datasets.md), not from a gs:// URL")
    return problems


def check_config(config) -> None:
    """Every setting that can be checked before a model or a dataset is read; raises naming the key."""
    problems = []
    if not config.ks or any(not isinstance(k, int) or k < 1 for k in config.ks):
        problems.append(f"config.ks: must be positive integers, got {tuple(config.ks)}")
    for key in ("top_k", "batch_size", "sequence_length", "read_ahead"):
        if not isinstance(config[key], int) or config[key] < 1:
            problems.append(f"config.{key}: must be a positive integer, got {config[key]!r}")
    if isinstance(config.stall_timeout, bool) or not isinstance(config.stall_timeout, (int, float)) or not (
            config.stall_timeout >= 0):
        problems.append(f"config.stall_timeout: must be seconds >= 0 (0: wait for ever), got {config.stall_timeout!r}")
    if not isinstance(config.save_predictions, int) or config.save_predictions < 0:
        problems.append(f"config.save_predictions: must be a number of queries (0: none), got "
                        f"{config.save_predictions!r}")
    if config.save_only_wrong and not config.save_predictions:
        problems.append("config.save_only_wrong: set config.save_predictions to how many queries to draw")
    unknown = [n for n in dataset_names(config) if n not in DATASETS and n != OWN_FOLDERS]
    if unknown or not dataset_names(config):
        problems.append(f"config.datasets (the --config variant): unknown {unknown or 'none given'}; choose from "
                        f"{sorted(DATASETS) + [OWN_FOLDERS]}")
    if OWN_FOLDERS in dataset_names(config):
        for key in ("database_folder", "queries_folder"):
            if not config[key]:
                problems.append(f"config.{key}: datasets={OWN_FOLDERS} needs the folder of your \"@\"-format images")
        if not config.positive_radius > 0:
            problems.append(f"config.positive_radius: must be positive metres, got {config.positive_radius!r}")
    if config.attention_implementation not in ("", *filter(None, ATTENTION_IMPLEMENTATIONS)):
        problems.append(f"config.attention_implementation: must be '' (the platform's) or one of "
                        f"{list(filter(None, ATTENTION_IMPLEMENTATIONS))}, got {config.attention_implementation!r}")
    if config.store_dtype not in [d.name for d in STORE_DTYPES]:
        problems.append(f"config.store_dtype: must be one of {[d.name for d in STORE_DTYPES]}, got "
                        f"{config.store_dtype!r}")
    if not isinstance(config.resume, bool):
        problems.append(f"config.resume: must be True or False, got {config.resume!r}")
    try:
        search, projection = search_settings(config)
        problems += [f"config.{problem}" for problem in search.problems() + projection.problems()]
    except TypeError as error:  # a key that the index or projection settings do not have
        problems.append(f"config.index / config.projection: {error}")
    problems += _location_problems(config)
    if problems:
        raise ValueError("; ".join(problems))
