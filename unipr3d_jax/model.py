"""UniPR-3D: one place descriptor for an image or a sequence of images.

The VGGT backbone encodes the frames; the 3D head pools the last aggregator layer (registers and patches) and the
2D head pools the DINOv2 outputs (class token, registers, patches). The descriptor is
[3D patch OT | 3D registers | 2D patch OT | 2D class | 2D registers], not renormalised as a whole. The heads'
parameters keep the reference's names: geo_salad_head (3D) and dino_salad_head (2D).
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from unipr3d_jax.backbone import VGGTBackbone
from unipr3d_jax.config import BackboneConfig, UniPR3DConfig
from unipr3d_jax.heads import SaladHead
from unipr3d_jax.lora import LoRADense, fold_adapters


def check_frame_mask(frame_mask, batch: int, frames: int):
    """Checks the shape and dtype of a (batch, frames) mask, and its values when they are known (not traced).

    Frame 0 is the anchor of each sequence (it gets the first-frame tokens), so it must be real; that also rules
    out empty sequences. Under `jit` the values cannot be checked here: such sequences get NaN descriptors.
    """
    if frame_mask is None:
        return None
    if tuple(frame_mask.shape) != (batch, frames) or frame_mask.dtype != jnp.bool_:
        raise ValueError(f"frame_mask must be boolean (batch, frames) = {(batch, frames)}, "
                         f"got {frame_mask.dtype} {tuple(frame_mask.shape)}")
    if not isinstance(frame_mask, jax.core.Tracer):
        bad = np.flatnonzero(~np.asarray(frame_mask)[:, 0])
        if bad.size:
            raise ValueError(f"frame_mask: sequence(s) {bad.tolist()} have their first frame masked; frame 0 is "
                             "the anchor and must be a real frame (put real frames first, padding last)")
    return frame_mask


class UniPR3D(nn.Module):
    """Images (B, S, H, W, 3) in [0, 1] to descriptors (B, D) float32, D = `config.descriptor_dim`.

    `frame_mask` (B, S), True for real frames, lets sequences of different lengths share a batch: padded frames
    are left out of global attention, pooling and transport (their pixels are replaced by zeros first).
    `deterministic=False` enables dropout (heads, LoRA) and needs the rng "dropout". `dino`: the images'
    DINOv2 outputs, precomputed with `backbone.encode_frames` (the inference engine's frame cache).
    """

    config: UniPR3DConfig

    @nn.compact
    def __call__(self, images, frame_mask=None, deterministic: bool = True, dino=None):
        c = self.config
        if images.ndim != 5:
            raise ValueError(f"images must be (batch, frames, height, width, 3), got shape {images.shape}")
        batch, frames = images.shape[:2]
        frame_mask = check_frame_mask(frame_mask, batch, frames)
        if frame_mask is not None:
            images = jnp.where(frame_mask[:, :, None, None, None], images, jnp.zeros((), images.dtype))
        out = VGGTBackbone(c.backbone, name="aggregator")(images, frame_mask, deterministic=deterministic, dino=dino)
        tokens_2d = jnp.concatenate([out["dino_cls"][:, :, None], out["dino_registers"], out["dino_patches"]],
                                    axis=2)
        head = functools.partial(SaladHead, c.heads, out["patch_start_idx"])
        descriptor_3d = head(use_first_token=False, name="geo_salad_head")(out["layers"][-1], frame_mask,
                                                                           deterministic)
        descriptor_2d = head(use_first_token=True, name="dino_salad_head")(tokens_2d, frame_mask, deterministic)
        descriptor = jnp.concatenate([descriptor_3d, descriptor_2d], axis=-1)
        if frame_mask is not None:
            descriptor = jnp.where(frame_mask[:, :1], descriptor, jnp.nan)
        return descriptor


def init_unipr3d(config: UniPR3DConfig, rng, frames: int = 2, loaded: tuple[tuple[str, ...], ...] = ()):
    """Random variables ({"params"}, plus {"lora"} when config.backbone.lora_rank > 0) for this config.

    `loaded`: path prefixes, e.g. ("params", "aggregator"), of variables the caller replaces with weights it loads.
    They are not drawn, only shaped (jax.ShapeDtypeStruct leaves): the program computes just the others (at full
    size the aggregator is 909 of the model's 919 million parameters). The others get the values a whole init gives.
    """
    images = _smallest_images(config, frames)
    # The variables do not depend on how attention is computed: XLA's, which builds for any platform and batch.
    shaping = UniPR3D(config.replace(attention_implementation="xla"))
    shaped = {}  # the loaded leaves' shapes, seen while tracing

    def drawn(key):
        flat = traverse_util.flatten_dict(shaping.init(key, images))
        shaped.update({p: jax.ShapeDtypeStruct(v.shape, v.dtype) for p, v in flat.items()
                       if any(p[:len(prefix)] == prefix for prefix in loaded)})
        return {p: v for p, v in flat.items() if p not in shaped}

    values = jax.jit(drawn)(rng)
    return UniPR3D(config), traverse_util.unflatten_dict({**values, **shaped})


def variable_shapes(config: BackboneConfig | UniPR3DConfig) -> dict[tuple[str, ...], tuple[int, ...]]:
    """Every variable leaf's path (collection first) and shape for this config of the whole model or of a backbone
    alone, without allocating anything. The aggregator is traced in its scanned layout, one layer pair instead of
    every one (the full model: 1.2 s instead of 3 s here), and split into blocks for the per-block one."""
    from unipr3d_jax.weights.layer_stacking import unstack_layers  # the weights package imports this module

    scanned = config.replace(scan_layers=True)
    per_block = not (config.backbone if isinstance(config, UniPR3DConfig) else config).scan_layers

    def variables(key):
        if isinstance(config, UniPR3DConfig):
            tree = init_unipr3d(scanned, key)[1]
        else:
            tree = VGGTBackbone(scanned).init(key, jnp.zeros((1, 2, config.patch_size, config.patch_size, 3)))
        return unstack_layers(tree) if per_block else tree

    abstract = jax.eval_shape(variables, jax.random.key(0))
    return {path: tuple(leaf.shape) for path, leaf in traverse_util.flatten_dict(abstract).items()}


def merge_lora(model: UniPR3D, variables: dict) -> dict:
    """Folds the model's LoRA adapters into the base kernels and drops the "lora" collection; `model.apply` on the
    result gives the same descriptors, without the adapters' extra matmuls."""
    lora = model.config.backbone.lora
    if lora is None:
        raise ValueError("the model has no LoRA adapters (lora_rank=0); nothing to merge")
    return fold_adapters(variables, lora.scaling)


def inference_form(model: UniPR3D, variables: dict) -> tuple[UniPR3D, dict]:
    """The model and variables that describe places, giving the descriptors `model.apply(variables, ...)` gives
    without work a forward pass would repeat on every call: LoRA adapters folded into their base kernels (what
    loralib's eval mode computes: no adapter matmuls, no adapter-sized activations), and the kernels and biases of
    the layers that compute in the compute dtype stored in it (each casts them on every call; the same values)."""
    if model.config.backbone.lora is not None:
        model, variables = UniPR3D(model.config.replace(lora_rank=0)), merge_lora(model, variables)
    dtype = jnp.dtype(model.config.backbone.compute_dtype)
    if dtype == jnp.float32:
        return model, variables
    casting = _layers_computing_in(model, variables, dtype)
    params = {path: leaf.astype(dtype) if path[:-1] in casting and path[-1] in ("kernel", "bias") else leaf
              for path, leaf in traverse_util.flatten_dict(variables["params"]).items()}
    return model, {**variables, "params": traverse_util.unflatten_dict(params)}


def _layers_computing_in(model: UniPR3D, variables: dict, dtype) -> set[tuple[str, ...]]:
    """The module paths of the model's dense and convolution layers that cast their weights to `dtype`, seen while
    tracing one forward pass (no computation)."""
    found = set()

    def record(call, args, kwargs, context):
        layer = context.module
        if (context.method_name == "__call__" and isinstance(layer, (LoRADense, nn.Conv))
                and jnp.dtype(layer.dtype) == dtype):
            found.add(layer.path)
        return call(*args, **kwargs)

    shaping = UniPR3D(model.config.replace(attention_implementation="xla"))  # any platform: the layers are the same
    with nn.intercept_methods(record):
        jax.eval_shape(lambda v: shaping.apply(v, _smallest_images(model.config)), variables)
    return found


def _smallest_images(config: UniPR3DConfig, frames: int = 2) -> jax.Array:
    """Zero images just large enough for every part of the model (the heads' dustbin needs enough patch tokens)."""
    grid = math.isqrt(config.heads.num_clusters // frames) + 1
    side = grid * config.backbone.patch_size
    return jnp.zeros((1, frames, side, side, 3), jnp.float32)
