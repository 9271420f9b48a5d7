"""The model a run trains and its starting variables: converted VGGT weights for the aggregator, optionally the
heads of an earlier UniPR-3D model, fresh LoRA adapters (A random, B zero) and random heads otherwise."""

from __future__ import annotations

from flax import traverse_util

from unipr3d_jax.config import RUNTIME_FIELDS, BackboneConfig, UniPR3DConfig
from unipr3d_jax.model import init_unipr3d
from unipr3d_jax.training.optimizer import HEADS
from unipr3d_jax.training.settings import ConfigError, model_from_section
from unipr3d_jax.weights import load_backbone, load_unipr3d


# Backbone fields that weights do not fix: how the model computes, its parameter layout, the LoRA training adds.
_NOT_IN_WEIGHTS = {*RUNTIME_FIELDS, "scan_layers", "lora_rank", "lora_alpha", "lora_dropout"}


def check_backbone_fits(model: UniPR3DConfig, weights: BackboneConfig, source: str) -> None:
    """The weights' sizes must be the config's: a run trains the model its config describes."""
    ours, theirs = model.backbone.to_dict(), weights.to_dict()
    differ = sorted(k for k in ours if k not in _NOT_IN_WEIGHTS and ours[k] != theirs[k])
    if differ:
        raise ConfigError(f"init.backbone={source} has other sizes than config.model.backbone: " + ", ".join(
            f"{k} {theirs[k]!r} (config: {ours[k]!r})" for k in differ) + "; set config.model.backbone to the "
            "weights' sizes (their config.json)")


def _replace_subtree(variables: dict, loaded: dict, prefix: tuple, source: str) -> dict:
    """variables with every leaf under `prefix` taken from `loaded` (same paths and shapes, or an error)."""
    flat = traverse_util.flatten_dict(variables)
    ours = {p: v for p, v in flat.items() if p[:len(prefix)] == prefix}
    theirs = {p: v for p, v in traverse_util.flatten_dict(loaded).items() if p[:len(prefix)] == prefix}
    missing, extra = sorted(set(ours) - set(theirs)), sorted(set(theirs) - set(ours))
    wrong = [p for p in ours if p in theirs and ours[p].shape != theirs[p].shape]
    if missing or extra or wrong:
        raise ValueError(f"{source}: does not fit the training model under {'/'.join(prefix)}: missing "
                         f"{['/'.join(p) for p in missing[:5]]}, unexpected {['/'.join(p) for p in extra[:5]]}, "
                         f"shape mismatches {['/'.join(p) for p in wrong[:5]]}")
    flat.update(theirs)
    return traverse_util.unflatten_dict(flat)


def initial_model(config, rng) -> tuple[UniPR3DConfig, dict]:
    """(model config, variables) to start a run from, as config.init asks."""
    init = config.init
    model = model_from_section(config)
    loaded = ((("params", "aggregator"),) if init.backbone else ()) + (
        tuple(("params", head) for head in HEADS) if init.heads else ())
    _, variables = init_unipr3d(model, rng, loaded=loaded)
    if init.backbone:
        backbone, backbone_variables = load_backbone(init.backbone, scan_layers=model.backbone.scan_layers)
        check_backbone_fits(model, backbone.config, init.backbone)
        variables = _replace_subtree(variables, {"params": {"aggregator": backbone_variables["params"]}},
                                     ("params", "aggregator"), f"init.backbone={init.backbone}")
    if init.heads:
        _, source = load_unipr3d(init.heads, stored_lora=init.stored_lora)
        for head in HEADS:
            variables = _replace_subtree(variables, source, ("params", head), f"init.heads={init.heads}")
    return model, variables
