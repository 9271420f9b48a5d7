"""Every training setting with its default; the files in configs/ start from `base_config()` and change what their
recipe needs. `check_config` rejects a config that cannot run before anything is loaded or compiled."""

from __future__ import annotations

import jax
from ml_collections import ConfigDict, config_dict

from unipr3d_jax.compile_cache import default_folder
from unipr3d_jax.config import BackboneConfig, UniPR3DConfig, platform_compute_dtype, tiny_unipr3d
from unipr3d_jax.data.pipelines import DEFAULT_READ_AHEAD
from unipr3d_jax.data.registry import DATASETS, dataset_folder
from unipr3d_jax.locations import LocationError, is_bucket, location
from unipr3d_jax.sharding import DISTRIBUTED_DEFAULTS
from unipr3d_jax.training.data import KINDS, SOURCES
from unipr3d_jax.training.optimizer import SCHEDULES
from unipr3d_jax.training.step import LOSSES
from unipr3d_jax.weights.hub import HUB_PREFIX


def base_config() -> ConfigDict:
    c = ConfigDict()
    c.workdir = "runs/train"  # checkpoints, metrics, the resolved config and the exported model; resumed from
    c.seed = 0
    # Compiled programs are kept here (in a folder per processor) for the next run; "" compiles every time.
    c.compile_cache = default_folder()
    # Several hosts: jax.distributed.initialize() before anything else, with the cluster found automatically (TPU,
    # Slurm, Open MPI) or, when coordinator_address is set, these explicit settings.
    c.distributed = ConfigDict(dict(DISTRIBUTED_DEFAULTS))
    c.batch_size = 3  # global micro-batch: MSLS queries (each with its positives and negatives) or GSV places
    c.grad_accumulation = 1  # micro-batches per optimiser update
    c.max_steps = 0  # stop after this many micro-batches (0: run every stage to the end)
    c.max_bad_steps = 10  # consecutive non-finite micro-batches tolerated before the run stops
    c.log_every_steps = 10
    # Resuming a workdir with other model, data, loss or optimiser settings than it started with is refused, naming
    # them; True resumes anyway (the settings that may always change are in training/workdir.py).
    c.resume_with_changes = False

    c.data = ConfigDict(dict(
        kind="msls", root="", cities=(), image_size=(392, 518), sequence_length=5, positive_radius=10.0,
        negative_radius=25.0, num_positives=2, num_negatives=8, queries_per_epoch=4000, images_per_place=4,
        augment=True, workers=0, on_bad_image="raise",
        # batches read ahead of the step (in each worker process, 4 more in its lane): the host's memory bound
        read_ahead=DEFAULT_READ_AHEAD,
        stall_timeout=600,  # seconds without a batch before the run stops naming the workers' state (0: wait)
        # "tfds": the images and tables from a TFDS build (python -m unipr3d_jax.data.build_tfds) in tfds_dir, its
        # <data-dir>/<dataset>/<version> folder, instead of the folder data.root
        source="folder", tfds_dir=""))
    # The trained model, exactly the fields of UniPR3DConfig.to_dict(); weights in init.backbone must have these sizes.
    c.model = model_section(UniPR3DConfig(BackboneConfig(lora_rank=8, lora_alpha=16.0, lora_dropout=0.1)))
    c.init = ConfigDict(dict(
        backbone="",  # converted VGGT directory or VGGT checkpoint: the aggregator (DINOv2 included)
        heads="",  # a UniPR-3D model (converted, released or exported by a run) whose heads start the training
        stored_lora="apply",
        random=False))  # allow random initialisation of everything init.backbone would give (tests, demos)
    c.loss = ConfigDict(dict(name="semi_hard_triplet", margin=0.1, epsilon=0.1, alpha=1.0, beta=50.0, base=0.0))
    c.optimizer = ConfigDict(dict(
        learning_rate=1e-5, weight_decay=9.5e-9, b1=0.9, b2=0.999, eps=1e-8, schedule="linear",
        end_factor=0.2, decay_steps=4000, warmup_epochs=0.5,
        total_steps=0))  # warmup_cosine: optimiser updates to decay over (0: the stage's length)
    # Each stage trains some variables for some epochs, with its own optimiser and schedule.
    c.stages = [ConfigDict(dict(name="heads_lora", epochs=8, trainable=("heads", "lora")))]
    c.mesh = ConfigDict(dict(
        devices=0,  # how many of the devices to use (0: all)
        model=1))  # devices per parameter copy; the others split the batch
    c.checkpoint = ConfigDict(dict(every_steps=500, keep=3))
    c.validation = ConfigDict(dict(
        dataset="", data_root="", sequence_length=5,
        every_steps=0,  # 0: at the end of every epoch
        ks=(1, 5, 10), batch_size=4))
    c.mining = ConfigDict(dict(
        cached=False,  # refresh hard negatives from a cached candidate pool at every epoch (MSLS only)
        pool_size=1000, batch_size=4))
    return c


def model_section(model: UniPR3DConfig) -> ConfigDict:
    section = ConfigDict(model.to_dict())
    section.backbone.compute_dtype = ""  # unset: the platform's (config.platform_compute_dtype)
    # Typed, so that --config.model.backbone.attention_implementation=cudnn can set what defaults to None.
    section.backbone.attention_implementation = config_dict.placeholder(str)
    section.backbone.attention_implementation = model.backbone.attention_implementation
    return section


def model_from_section(config: ConfigDict, platform: str | None = None) -> UniPR3DConfig:
    """The UniPR3DConfig of `config.model` on `platform` (default: JAX's backend), which decides an unset compute
    dtype; a field the dataclasses refuse is a ConfigError naming its key."""
    section = config.model.to_dict()
    section["backbone"]["compute_dtype"] = section["backbone"]["compute_dtype"] or platform_compute_dtype(platform)
    try:
        return UniPR3DConfig.from_dict(section, "config.model")
    except (TypeError, ValueError) as error:  # the dataclasses name their fields as BackboneConfig.<field>
        message = str(error).replace("BackboneConfig.", "config.model.backbone.").replace("HeadConfig.",
                                                                                          "config.model.heads.")
        raise ConfigError(message) from error


def apply_variants(config: ConfigDict, variant: str, variants: dict) -> ConfigDict:
    """Applies comma-separated named changes (the part after ':' in --config), in order."""
    for name in [v.strip() for v in variant.split(",") if v.strip()]:
        if name not in variants:
            raise ValueError(f"unknown config variant {name!r}; choose from {sorted(variants)}")
        variants[name](config)
    return config


class ConfigError(ValueError):
    """A setting that cannot work; the message names the key."""


def _fail(key: str, problem: str):
    raise ConfigError(f"config.{key}: {problem}")


def check_config(config: ConfigDict, device_count: int | None = None) -> None:
    """The settings, then the data and weights they name; raises naming the key to fix."""
    check_settings(config, device_count)
    check_paths(config)


def check_settings(config: ConfigDict, device_count: int | None = None) -> None:
    """Every check that needs no files, on `device_count` devices (default: JAX's); raises naming the key to fix."""
    devices = jax.device_count() if device_count is None else device_count
    if not 0 <= config.mesh.devices <= devices:
        _fail("mesh.devices", f"must be between 0 (all) and the {devices} devices, got {config.mesh.devices}")
    devices = config.mesh.devices or devices
    d = config.data
    if d.kind not in KINDS:
        _fail("data.kind", f"must be one of {KINDS}, got {d.kind!r}")
    patch = model_from_section(config).backbone.patch_size
    if len(d.image_size) != 2 or any(int(s) != s or s < patch or s % patch for s in d.image_size):
        _fail("data.image_size", f"must be (height, width), positive multiples of the patch size {patch}; "
                                 f"got {tuple(d.image_size)}")
    if d.sequence_length < 1:
        _fail("data.sequence_length", f"must be >= 1, got {d.sequence_length}")
    if config.batch_size < 1:
        _fail("batch_size", f"must be >= 1, got {config.batch_size}")
    if config.mesh.model < 1 or devices % config.mesh.model:
        _fail("mesh.model", f"must divide the {devices} devices, got {config.mesh.model}")
    data_devices = devices // config.mesh.model
    if config.batch_size % data_devices:
        _fail("batch_size", f"{config.batch_size} is not divisible by the {data_devices} devices of the data axis")
    for key in ("max_steps", "max_bad_steps"):
        if not isinstance(config[key], int) or config[key] < 0:
            _fail(key, f"must be a non-negative integer, got {config[key]!r}")
    if config.log_every_steps < 1 or config.checkpoint.every_steps < 1 or config.checkpoint.keep < 1:
        _fail("checkpoint", "log_every_steps, checkpoint.every_steps and checkpoint.keep must be >= 1")
    if config.grad_accumulation < 1:
        _fail("grad_accumulation", f"must be >= 1, got {config.grad_accumulation}")
    if config.loss.name not in LOSSES:
        _fail("loss.name", f"must be one of {LOSSES}, got {config.loss.name!r}")
    if d.kind == "msls" and config.loss.name == "semi_hard_triplet" and (d.num_positives < 1 or d.num_negatives < 1):
        _fail("data.num_negatives", "the triplet loss needs at least one positive and one negative per query")
    if config.optimizer.schedule not in SCHEDULES:
        _fail("optimizer.schedule", f"must be one of {SCHEDULES}, got {config.optimizer.schedule!r}")
    if not config.stages:
        _fail("stages", "needs at least one stage")
    for i, stage in enumerate(config.stages):
        if set(stage) != {"name", "epochs", "trainable"} or stage["epochs"] <= 0 or not stage["trainable"]:
            _fail(f"stages[{i}]", f"needs name, epochs > 0 and a non-empty trainable list, got {dict(stage)}")
    if isinstance(d.stall_timeout, bool) or not isinstance(d.stall_timeout, (int, float)) or not d.stall_timeout >= 0:
        _fail("data.stall_timeout", f"must be seconds >= 0 (0: wait for ever), got {d.stall_timeout!r}")
    if isinstance(d.read_ahead, bool) or not isinstance(d.read_ahead, int) or d.read_ahead < 1:
        _fail("data.read_ahead", f"must be a whole number of batches >= 1, got {d.read_ahead!r}")
    if d.source not in SOURCES:
        _fail("data.source", f"must be one of {SOURCES}, got {d.source!r}")
    if config.mining.cached and d.kind != "msls":
        _fail("mining.cached", "cached hard-negative mining is for MSLS sequences only")
    for section in ("mining", "validation"):  # padded to the data devices, so any positive size works
        if config[section].batch_size < 1:
            _fail(f"{section}.batch_size", f"must be >= 1, got {config[section].batch_size}")
    v = config.validation
    if v.dataset and v.dataset not in DATASETS:
        _fail("validation.dataset", f"unknown dataset {v.dataset!r}; choose from {sorted(DATASETS)}")


def check_paths(config: ConfigDict) -> None:
    """Data and weights must exist (before minutes of loading or compiling are spent); every location is a local
    path or a gs:// URL."""
    _location(config, "workdir")
    if config.data.source == "tfds":
        if not config.data.tfds_dir or not (_location(config, "data.tfds_dir") / "dataset_info.json").is_file():
            _fail("data.tfds_dir", f"{config.data.tfds_dir!r} is not a TFDS build (a folder with dataset_info.json)")
    elif not config.data.root:
        _fail("data.root", f"set it to the {config.data.kind} dataset folder")
    elif is_bucket(_location(config, "data.root")):
        _fail("data.root", f"{config.data.root}: a dataset folder is read from a local disk or a mount (Cloud "
                           "Storage FUSE: docs/datasets.md); from a bucket, train from its TFDS build "
                           "(data.source=tfds, data.tfds_dir=gs://...)")
    elif not _location(config, "data.root").is_dir():
        _fail("data.root", f"{config.data.root} is not a directory")
    init = config.init
    if not init.backbone and not init.random:
        _fail("init.backbone", "set it to converted VGGT weights (python -m unipr3d_jax.convert "
                               "model.safetensors converted/vggt_1b), or set init.random=True to train from scratch")
    for key in ("backbone", "heads"):
        path = init[key]
        if path and not str(path).startswith(HUB_PREFIX) and not _location(config, f"init.{key}").exists():
            _fail(f"init.{key}", f"{path} does not exist")
    v = config.validation
    if v.dataset:
        if is_bucket(_location(config, "validation.data_root")):
            _fail("validation.data_root", f"{v.data_root}: evaluation sets are read from a local disk or a mount")
        root = dataset_folder(v.dataset, v.data_root)
        if not v.data_root or not root.is_dir():
            _fail("validation.data_root", f"{v.dataset} is read from <data_root>/{DATASETS[v.dataset].folder}, "
                                          f"which does not exist (data_root={v.data_root!r})")


def _location(config: ConfigDict, key: str):
    """The location a dotted key names; a ConfigError naming the key for a scheme nothing handles."""
    value = config
    for part in key.split("."):
        value = value[part]
    try:
        return location(value, f"config.{key}")
    except LocationError as error:
        raise ConfigError(str(error)) from None


def tiny_model(c: ConfigDict) -> None:
    """The tiny preset (unipr3d_jax.config.tiny_unipr3d) on small images, trained from random weights; the recipe's
    LoRA choice is kept (none stays none)."""
    lora = c.model.backbone.lora_rank > 0
    c.model = model_section(tiny_unipr3d() if lora else tiny_unipr3d(lora_rank=0))
    c.data.image_size = (56, 70)
    c.init.random = True
    c.checkpoint.every_steps = 20
    c.log_every_steps = 1
    c.validation.batch_size = 8
