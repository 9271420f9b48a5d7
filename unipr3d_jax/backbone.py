"""The VGGT aggregator: DINOv2 patch tokens, then alternating frame and global attention across frames."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from unipr3d_jax.attention import patch_positions, program_platform
from unipr3d_jax.config import BackboneConfig
from unipr3d_jax.dinov2 import DinoV2
from unipr3d_jax.images import IMAGENET_MEAN, IMAGENET_STD, check_image_batch, to_unit_interval
from unipr3d_jax.layers import Block
from unipr3d_jax.lora import LORA_COLLECTION, lora_is_active

AGGREGATOR_NORM_EPS = 1e-5  # PyTorch's LayerNorm default, used by every aggregator block
AGGREGATOR_LAYER_SCALE_INIT = 0.01
_TOKEN_INIT = nn.initializers.normal(0.02)
_REMAT_POLICIES = {"full": jax.checkpoint_policies.nothing_saveable,
                   "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable}


def resolve_layers(return_layers, depth: int) -> tuple[int, ...]:
    """Turns None (last layer), "all" or a sequence of (possibly negative) indices into sorted-as-given indices."""
    if return_layers is None:
        return (depth - 1,)
    if isinstance(return_layers, str):
        if return_layers != "all":
            raise ValueError(f"return_layers must be None, 'all' or a sequence of layer indices, got {return_layers!r}")
        return tuple(range(depth))
    if not isinstance(return_layers, Sequence) or not return_layers:
        raise ValueError(f"return_layers must be None, 'all' or a non-empty sequence of indices, got {return_layers!r}")
    resolved = []
    for index in return_layers:
        if not isinstance(index, int) or not -depth <= index < depth:
            raise ValueError(f"return_layers entry {index!r} is not a layer index in [-{depth}, {depth})")
        resolved.append(index % depth)
    return tuple(resolved)


def expand_special_tokens(token, batch: int, frames: int):
    """(1, 2, X, C) learned tokens to (batch, frames, X, C): slot 0 for frame 0, slot 1 for every later frame."""
    first = token[:, :1]
    later = jnp.broadcast_to(token[:, 1:2], (1, frames - 1) + token.shape[2:])
    tokens = jnp.concatenate([first, later], axis=1)
    return jnp.broadcast_to(tokens, (batch,) + tokens.shape[1:])


class VGGTBackbone(nn.Module):
    """VGGT's aggregator on images (B, S, H, W, 3) in [0, 1].

    Returns a dict with the DINOv2 outputs `dino_cls` (B, S, C), `dino_registers` (B, S, R, C), `dino_patches`
    (B, S, P, C), the requested aggregator layers `layers` (L, B, S, 1 + R + P, 2C), each the concatenation of a
    frame-block output and the following global-block output, and `patch_start_idx` (1 + R).

    `frame_mask` (B, S), True for real frames, removes padded frames from every global attention; frame 0 of each
    sequence is the anchor and must be real. With `config.lora_rank` > 0 the aggregator's adapters run whenever the
    variables hold the "lora" collection; `deterministic=False` enables their dropout (rng "dropout").
    """

    config: BackboneConfig

    @nn.compact
    def __call__(self, images, frame_mask=None, return_layers=None, deterministic: bool = True, dino=None):
        """`dino`, if given, holds the DINOv2 outputs of these images ({"cls", "registers", "patches"}, each
        (B, S, ...), from `encode_frames`), which are then used instead of running DINOv2 again."""
        c = self.config
        check_image_batch(images, c.patch_size)
        batch, frames, height, width, _ = images.shape
        layers_to_return = resolve_layers(return_layers, c.depth)
        key_mask = self._global_key_mask(frame_mask, batch, frames, height, width)
        lora = c.lora if lora_is_active(self, c.lora_rank) else None

        if dino is None:
            flat = normalize_images(images.reshape(batch * frames, height, width, 3))
            dino = DinoV2(c, name="patch_embed")(flat)
            dino = {k: v.reshape((batch, frames) + v.shape[1:]) for k, v in dino.items()}

        camera_token = self.param("camera_token", _TOKEN_INIT, (1, 2, 1, c.embed_dim))
        register_token = self.param("register_token", _TOKEN_INIT, (1, 2, c.num_register_tokens, c.embed_dim))
        tokens = jnp.concatenate([expand_special_tokens(camera_token, batch, frames),
                                  expand_special_tokens(register_token, batch, frames),
                                  dino["patches"]], axis=2)
        positions = patch_positions(height // c.patch_size, width // c.patch_size, c.patch_start_idx)
        sequence_positions = jnp.tile(positions, (frames, 1))  # global attention reuses per-frame positions

        if c.scan_layers:
            layers = self._scanned_layers(tokens, positions, sequence_positions, key_mask, lora, deterministic,
                                          layers_to_return)
        else:
            outputs = {}
            for i in range(max(layers_to_return) + 1):
                blocks = (make_block(c, f"frame_blocks_{i}", lora), make_block(c, f"global_blocks_{i}", lora))
                tokens, frame_out = run_pair(*blocks, tokens, positions, sequence_positions, key_mask, deterministic)
                if i in layers_to_return:
                    outputs[i] = jnp.concatenate([frame_out, tokens], axis=-1)
            layers = jnp.stack([outputs[i] for i in layers_to_return])

        return {
            "dino_cls": dino["cls"],
            "dino_registers": dino["registers"],
            "dino_patches": dino["patches"],
            "layers": layers,
            "patch_start_idx": c.patch_start_idx,
        }

    def _scanned_layers(self, tokens, positions, sequence_positions, key_mask, lora, deterministic, layers_to_return):
        """All `depth` pairs under one nn.scan; every layer's output is kept only when more than the last is asked
        for (the scan runs all layers either way)."""
        c = self.config
        keep_all = layers_to_return != (c.depth - 1,)
        scanned = nn.scan(LayerPair, variable_axes={"params": 0, LORA_COLLECTION: 0},
                          split_rngs={"params": True, "dropout": True}, in_axes=nn.broadcast, length=c.depth)
        (tokens, frame_out), per_layer = scanned(c, lora, deterministic, keep_all, name="layer_pairs")(
            (tokens, tokens), (positions, sequence_positions, key_mask))
        if keep_all:
            return per_layer[jnp.asarray(layers_to_return)]
        return jnp.concatenate([frame_out, tokens], axis=-1)[None]

    def _global_key_mask(self, frame_mask, batch, frames, height, width):
        if frame_mask is None:
            return None
        if tuple(frame_mask.shape) != (batch, frames) or frame_mask.dtype != jnp.bool_:
            raise ValueError(f"frame_mask must be boolean (batch, frames) = {(batch, frames)}, "
                             f"got {frame_mask.dtype} {tuple(frame_mask.shape)}")
        c = self.config
        tokens_per_frame = c.patch_start_idx + (height // c.patch_size) * (width // c.patch_size)
        key_valid = jnp.repeat(frame_mask, tokens_per_frame, axis=1)
        return key_valid[:, None, None, :]  # (batch, heads, queries, keys) by broadcasting


def make_block(config: BackboneConfig, name: str, lora) -> Block:
    """One aggregator block (rematerialised as config.remat says), created in the calling module's scope."""
    c = config
    remat = resolved_remat(c.remat)
    block = Block if remat == "none" else nn.remat(Block, policy=_REMAT_POLICIES[remat],
                                                   static_argnums=(4,))  # (self, x, positions, mask, det.)
    return block(c.num_heads, c.mlp_dim, AGGREGATOR_NORM_EPS, qk_norm=True, rope_frequency=c.rope_frequency,
                 layer_scale_init=AGGREGATOR_LAYER_SCALE_INIT, implementation=c.attention_implementation,
                 lora=lora, dtype=c.compute_dtype, name=name)


def resolved_remat(remat: str) -> str:
    """The policy "auto" stands for on the platform the program is built for: every block recomputed on GPU and
    TPU, where the activations of a seq5 step would not fit otherwise, none on CPU (the host's memory, and the
    parity runs). A forward pass compiles to the same program either way."""
    if remat != "auto":
        return remat
    return "none" if program_platform() == "cpu" else "full"


def run_pair(frame_block, global_block, tokens, positions, sequence_positions, key_mask, deterministic):
    """(global block output, frame block output), each (B, S, T, C): attention within each frame, then across
    the frames of each sequence."""
    batch, frames, tokens_per_frame, width = tokens.shape
    frame_out = frame_block(tokens.reshape(batch * frames, tokens_per_frame, width), positions, None, deterministic)
    frame_out = frame_out.reshape(batch, frames, tokens_per_frame, width)
    global_out = global_block(frame_out.reshape(batch, frames * tokens_per_frame, width), sequence_positions,
                              key_mask, deterministic)
    return global_out.reshape(batch, frames, tokens_per_frame, width), frame_out


class LayerPair(nn.Module):
    """One frame block and one global block, as the body of the scanned aggregator (carry: (tokens, frame out))."""

    config: BackboneConfig
    lora: object
    deterministic: bool
    keep_output: bool

    @nn.compact
    def __call__(self, carry, broadcast):
        positions, sequence_positions, key_mask = broadcast
        blocks = (make_block(self.config, "frame_block", self.lora), make_block(self.config, "global_block", self.lora))
        tokens, frame_out = run_pair(*blocks, carry[0], positions, sequence_positions, key_mask, self.deterministic)
        output = jnp.concatenate([frame_out, tokens], axis=-1) if self.keep_output else None
        return (tokens, frame_out), output


def normalize_images(images):
    """Images (uint8, or float32 in [0, 1]) to DINOv2's input: ImageNet mean and std per channel."""
    images = to_unit_interval(images)
    return (images - jnp.asarray(IMAGENET_MEAN, images.dtype)) / jnp.asarray(IMAGENET_STD, images.dtype)


def encode_frames(config: BackboneConfig, variables: dict, images):
    """DINOv2 outputs {"cls": (N, C), "registers": (N, R, C), "patches": (N, P, C)} of frames (N, H, W, 3) in
    [0, 1], with the backbone's (or a UniPR-3D model's) variables: what the backbone computes for each frame
    before any frame sees another, so it can be computed once per frame and reused (the `dino` argument)."""
    params = variables["params"]
    params = params["aggregator"] if "aggregator" in params else params
    return DinoV2(config).apply({"params": params["patch_embed"]}, normalize_images(images))


def init_backbone(config: BackboneConfig, rng, image_hw: tuple[int, int] = (28, 28), frames: int = 2):
    """Random parameters for a backbone of this config (frames >= 2 so both token slots are used)."""
    images = jnp.zeros((1, frames) + tuple(image_hw) + (3,), jnp.float32)
    # The variables do not depend on how attention is computed: XLA's, which builds for any platform and batch.
    shaping = VGGTBackbone(config.replace(attention_implementation="xla"))
    return VGGTBackbone(config), jax.jit(shaping.init)(rng, images)
