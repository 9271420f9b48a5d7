"""The model a run trains and its starting variables: converted VGGT weights for the aggregator, optionally the
heads of an earlier UniPR-3D model, fresh LoRA adapters (A random, B zero) and random heads otherwise."""

from __future__ import annotations

from flax import traverse_util

from unipr3d_jax.config import BackboneConfig, HeadConfig, UniPR3DConfig, preset
from unipr3d_jax.model import init_unipr3d
from unipr3d_jax.training.optimizer import HEADS
from unipr3d_jax.weights import load_backbone, load_unipr3d


def model_config(config, backbone: BackboneConfig | None = None) -> UniPR3DConfig:
    """The training model: the given backbone's sizes (or the config's preset), with the config's LoRA and
    compute settings."""
    m = config.model
    base = backbone if backbone is not None else preset(m.size, **m.backbone.to_dict())
    base = base.replace(lora_rank=m.lora_rank, lora_alpha=m.lora_alpha, lora_dropout=m.lora_dropout,
                        compute_dtype=m.compute_dtype, remat=m.remat, scan_layers=m.scan_layers,
                        attention_implementation=m.attention_implementation or None)
    return UniPR3DConfig(base, HeadConfig.from_dict(m.heads.to_dict(), "config.model.heads"))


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
    backbone_variables = None
    backbone = None
    if init.backbone:
        backbone_model, backbone_variables = load_backbone(init.backbone, scan_layers=config.model.scan_layers)
        backbone = backbone_model.config
    mc = model_config(config, backbone)
    _, variables = init_unipr3d(mc, rng)
    if backbone_variables is not None:
        variables = _replace_subtree(variables, {"params": {"aggregator": backbone_variables["params"]}},
                                     ("params", "aggregator"), f"init.backbone={init.backbone}")
    if init.heads:
        _, source = load_unipr3d(init.heads, stored_lora=init.stored_lora)
        for head in HEADS:
            variables = _replace_subtree(variables, source, ("params", head), f"init.heads={init.heads}")
    return mc, variables
