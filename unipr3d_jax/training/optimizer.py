"""What trains and how: trainable-variable selection, the AdamW optimiser, learning-rate schedules, accumulation."""

from __future__ import annotations

from collections.abc import Sequence

import optax
from flax import traverse_util

from unipr3d_jax.lora import LORA_COLLECTION

HEADS = ("geo_salad_head", "dino_salad_head")
SCHEDULES = ("linear", "warmup_cosine", "constant")


def _selects(group: str, path: tuple[str, ...]) -> bool:
    """Whether a variable path (collection, module, ..., name) belongs to a trainable group.

    Groups: "heads" (both descriptor heads), "lora" (every adapter), or a module path in "params" such as
    "aggregator/frame_blocks_23" or "aggregator/patch_embed/blocks_23" (the last DINOv2 block)."""
    if group == "heads":
        return path[0] == "params" and path[1] in HEADS
    if group == "lora":
        return path[0] == LORA_COLLECTION
    prefix = tuple(group.split("/"))
    return path[0] == "params" and path[1:1 + len(prefix)] == prefix


def trainable_paths(variables: dict, groups: Sequence[str]) -> frozenset[tuple[str, ...]]:
    """The flattened paths of the variables the groups select; every group must select something."""
    paths = traverse_util.flatten_dict(variables).keys()
    selected = set()
    for group in groups:
        chosen = {p for p in paths if _selects(group, p)}
        if not chosen:
            raise ValueError(f"trainable group {group!r} selects no variable; use 'heads', 'lora' (needs "
                             "model.lora_rank > 0) or a module path under params such as "
                             "'aggregator/frame_blocks_23'")
        selected |= chosen
    return frozenset(selected)


def split_variables(variables: dict, paths: frozenset) -> tuple[dict, dict]:
    """(trainable, frozen) nested dicts; `merge_variables` puts them back together."""
    flat = traverse_util.flatten_dict(variables)
    trainable = {p: v for p, v in flat.items() if p in paths}
    frozen = {p: v for p, v in flat.items() if p not in paths}
    return traverse_util.unflatten_dict(trainable), traverse_util.unflatten_dict(frozen)


def merge_variables(trainable: dict, frozen: dict) -> dict:
    flat = traverse_util.flatten_dict(frozen)
    flat.update(traverse_util.flatten_dict(trainable))
    return traverse_util.unflatten_dict(flat)


def learning_rate_schedule(config, steps_per_epoch: int) -> optax.Schedule:
    """Per optimiser update (not per micro-batch). "linear": PyTorch's LinearLR from 1 to end_factor over
    decay_steps, then constant; "warmup_cosine": linear warm-up over warmup_epochs, cosine decay to the end."""
    lr = config.learning_rate
    if config.schedule == "linear":
        return optax.linear_schedule(lr, lr * config.end_factor, config.decay_steps)
    if config.schedule == "warmup_cosine":
        warmup = max(1, round(config.warmup_epochs * steps_per_epoch))
        return optax.warmup_cosine_decay_schedule(0.0, lr, warmup, max(config.total_steps, warmup + 1))
    if config.schedule == "constant":
        return optax.constant_schedule(lr)
    raise ValueError(f"optimizer.schedule must be one of {SCHEDULES}, got {config.schedule!r}")


def make_optimizer(config, schedule: optax.Schedule, accumulation: int) -> optax.MultiSteps:
    """AdamW with PyTorch's defaults for what the config leaves out; its update is applied every `accumulation`
    micro-batches, on their mean gradient (as Lightning's accumulate_grad_batches)."""
    adamw = optax.adamw(schedule, b1=config.b1, b2=config.b2, eps=config.eps, weight_decay=config.weight_decay)
    return optax.MultiSteps(adamw, every_k_schedule=accumulation)
