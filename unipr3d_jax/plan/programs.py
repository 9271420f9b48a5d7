"""The programs a run builds, with abstract parameters and inputs (shapes, dtypes and shardings; no weights, no
data): the train step of a training recipe, built by the functions `train.py` uses, and the evaluation forward,
built by the engine `eval.py` uses. Built on a mesh of the target's devices, they make that platform's choices
(attention kernel, eval's compute dtype) as the run does there."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from unipr3d_jax import eval_settings
from unipr3d_jax.config import UniPR3DConfig, platform_compute_dtype
from unipr3d_jax.inference import compiled_programs
from unipr3d_jax.model import UniPR3D, inference_form, init_unipr3d
from unipr3d_jax.sharding import abstract_on_mesh, batch_sharding, data_axis_size, make_mesh
from unipr3d_jax.training.data import batch_shapes
from unipr3d_jax.training.loop import abstract_state, plan_stages, stage_optimizer
from unipr3d_jax.training import settings as training_settings
from unipr3d_jax.training.settings import model_from_section
from unipr3d_jax.training.step import compile_train_step, loss_function
from unipr3d_jax.weights.model_dir import CONFIG_FILE, config_from_json

TRAIN_STEP, EVAL_FORWARD = "train_step", "eval_forward"


@dataclasses.dataclass(frozen=True)
class Program:
    name: str
    batch_size: int  # global: micro-batch for a train step, items for the eval forward
    images_per_batch: int
    function: Callable  # jitted
    args: tuple  # ShapeDtypeStructs with shardings
    compute_dtype: str
    attention: str  # the implementation set, or "default" (attention.default_implementation of the platform)


def is_training_config(config) -> bool:
    return "stages" in config


def build(config, devices, batch_size: int | None = None) -> Program:
    """The program of `config` (a training recipe or eval's config) on a mesh over `devices`, at `batch_size`
    (default: the config's)."""
    return (train_program if is_training_config(config) else eval_program)(config, devices, batch_size)


def check_settings(config, devices: int, batch_size: int | None = None) -> None:
    """The checks train.py or eval.py makes of the settings (not of the files they name) on `devices` devices, with
    the batch the planner compiles; raises naming the key."""
    if not is_training_config(config):
        eval_settings.check_config(config)
        return
    config = config.copy_and_resolve_references()
    config.batch_size = batch_size or config.batch_size
    training_settings.check_settings(config, devices)


def counting_config(config, recompute: bool = True):
    """A copy of `config` whose program XLA's cost analysis counts whole: XLA's attention (a fused kernel's custom
    call counts nothing), the layer pairs unrolled (a loop's body counts once) and, without `recompute`, no block
    rematerialised (a training step's model FLOPs, without the forward passes it computes twice)."""
    config = config.copy_and_resolve_references()
    if not is_training_config(config):
        config.attention_implementation = "xla"
        return config
    config.model.backbone.attention_implementation = "xla"
    config.model.backbone.scan_layers = False
    if not recompute:
        config.model.backbone.remat = "none"
    return config


def train_program(config, devices, batch_size: int | None = None) -> Program:
    """The first stage's train step, as `training.loop.Run` compiles it."""
    batch_size = batch_size or config.batch_size
    mesh = make_mesh(config.mesh.model, list(devices)[:config.mesh.devices or None])
    if batch_size % data_axis_size(mesh):
        raise ValueError(f"batch size {batch_size} is not divisible by the {data_axis_size(mesh)} devices of the "
                         "data axis")
    model_config = model_from_section(config, mesh.devices.flat[0].platform)
    stage = plan_stages(config, 1)[0]
    optimizer, _ = stage_optimizer(config, stage, 1)  # the schedule's length changes no shape
    state, paths = abstract_state(mesh, model_config, optimizer, stage)
    step = compile_train_step(mesh, state, model=UniPR3D(model_config),
                              loss_fn=loss_function(config.loss, config.data.num_positives), optimizer=optimizer,
                              paths=paths)
    batch = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=batch_sharding(mesh))
             for k, v in batch_shapes(config.data, batch_size).items()}
    images = int(np.prod(batch["images"].shape[:3]))
    return Program(TRAIN_STEP, batch_size, images, step, (state, batch), model_config.backbone.compute_dtype,
                   model_config.backbone.attention_implementation or "default")


def eval_model_config(config, platform: str) -> UniPR3DConfig:
    """The model eval.py would load: the checkpoint directory's stored config, or the released model's sizes; the
    compute dtype the run uses on `platform`."""
    if config.checkpoint:
        path = Path(config.checkpoint)
        if not (path / CONFIG_FILE).is_file():
            raise ValueError(f"config.checkpoint={config.checkpoint}: the planner reads a converted or exported model "
                             f"directory's {CONFIG_FILE} (no weights); leave it empty to plan the released model")
        model_config = config_from_json(path / CONFIG_FILE)
    else:
        model_config = UniPR3DConfig()
    return model_config.replace(compute_dtype=config.compute_dtype or platform_compute_dtype(platform),
                                attention_implementation=config.attention_implementation or None)


def eval_program(config, devices, batch_size: int | None = None) -> Program:
    """The forward pass of eval.py's Describer: (variables, images (batch, frames, H, W, 3)) -> descriptors."""
    mesh = make_mesh(1, list(devices))
    data = data_axis_size(mesh)
    batch_size = -(-(batch_size or config.batch_size) // data) * data  # the Describer's rounding
    model_config = eval_model_config(config, devices[0].platform)
    describing = {}  # the Describer's model and variables, as it runs them (`model.inference_form`)

    def described_variables():
        describing["model"], variables = inference_form(*init_unipr3d(model_config, jax.random.PRNGKey(0)))
        return variables

    variables = abstract_on_mesh(mesh, jax.eval_shape(described_variables))
    model = describing["model"]
    height, width = config.image_size
    images = jax.ShapeDtypeStruct((batch_size, config.sequence_length, height, width, 3), np.float32,
                                  sharding=batch_sharding(mesh))
    forward = compiled_programs(model, mesh)["forward"]
    return Program(EVAL_FORWARD, batch_size, batch_size * config.sequence_length, forward, (variables, images),
                   model_config.backbone.compute_dtype, model_config.backbone.attention_implementation or "default")
