"""Model sizes. One set of dataclasses builds VGGT-1B, the full UniPR-3D model and the tiny test models alike."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from unipr3d_jax.lora import LoRASettings

ATTENTION_IMPLEMENTATIONS = (None, "xla", "cudnn", "blockwise", "splash")
COMPUTE_DTYPES = ("float32", "bfloat16")
# Rematerialisation of each aggregator block in the backward pass: what the forward keeps (jax.checkpoint policies).
REMAT_POLICIES = ("auto", "none", "full", "dots")
# Backbone fields that change how the model computes, not which weights it has.
RUNTIME_FIELDS = ("attention_implementation", "compute_dtype", "remat")


def _replace(self, **changes: Any):
    unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
    if unknown:
        raise TypeError(f"unknown {type(self).__name__} field(s) {unknown}; known: "
                        f"{[f.name for f in dataclasses.fields(self)]}")
    return dataclasses.replace(self, **changes)


def _to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


def _from_dict(cls, values: dict[str, Any], source: str = "config"):
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{source}: unknown {cls.__name__} key(s) {unknown}; known: {sorted(known)}")
    return cls(**values)


def platform_compute_dtype(platform: str | None = None) -> str:
    """The compute dtype of loaded models, and of training where the recipe leaves it unset, on `platform` (default:
    JAX's backend): bfloat16 (with float32 parameters) on GPUs and TPUs, where the fused attention kernels take it
    and the recipes' steps fit; float32 on CPU, where bfloat16 matmuls are no faster and the parity tests run."""
    import jax

    return "float32" if (platform or jax.default_backend()) == "cpu" else "bfloat16"


@dataclasses.dataclass(frozen=True)
class BackboneConfig:
    """Sizes of the DINOv2 encoder and the VGGT aggregator.

    The defaults are VGGT-1B: DINOv2 ViT-L/14 with 4 registers, then 24 frame and 24 global blocks.
    """

    embed_dim: int = 1024
    depth: int = 24  # aggregator rounds: one frame block and one global block each
    num_heads: int = 16
    dino_depth: int = 24
    dino_num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    patch_size: int = 14
    pos_embed_grid: int = 37  # DINOv2's learned position grid is pos_embed_grid x pos_embed_grid
    rope_frequency: float = 100.0
    # None: blockwise on CPU, JAX's choice elsewhere; "xla", "cudnn", "blockwise" or "splash" (TPU) force one
    # (attention.py)
    attention_implementation: str | None = None
    # Adapters on qkv, proj, fc1 and fc2 of every aggregator block (never DINOv2); rank 0 means none.
    lora_rank: int = 0
    lora_alpha: float = 16.0
    lora_dropout: float = 0.1
    # Matmul and attention inputs; the residual stream, norms, softmax and heads stay float32 (autocast-style).
    compute_dtype: str = "float32"
    # "full" recomputes each aggregator block in the backward pass; "dots" keeps its matmul outputs; "auto" is "full"
    # on GPU and TPU (as the reference aggregator trains) and "none" on CPU (backbone.resolved_remat)
    remat: str = "auto"
    # The `depth` frame/global block pairs as one scanned block (one compiled layer pair instead of `depth`): its
    # parameters are stacked along a leading layer axis under "layer_pairs" (unipr3d_jax.weights.layer_stacking).
    scan_layers: bool = False

    def __post_init__(self):
        for name in ("embed_dim", "depth", "num_heads", "dino_depth", "dino_num_heads", "patch_size",
                     "pos_embed_grid", "num_register_tokens"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < (0 if name == "num_register_tokens" else 1):
                raise ValueError(f"BackboneConfig.{name} must be a positive integer, got {value!r}")
        for heads_name in ("num_heads", "dino_num_heads"):
            heads = getattr(self, heads_name)
            if self.embed_dim % heads:
                raise ValueError(f"BackboneConfig.embed_dim={self.embed_dim} is not divisible by {heads_name}={heads}")
        if (self.embed_dim // self.num_heads) % 4:
            raise ValueError(
                f"2D RoPE needs head_dim divisible by 4; embed_dim={self.embed_dim} / num_heads={self.num_heads} "
                f"gives {self.embed_dim // self.num_heads}")
        if not isinstance(self.lora_rank, int) or self.lora_rank < 0:
            raise ValueError(f"BackboneConfig.lora_rank must be a non-negative integer, got {self.lora_rank!r}")
        if not (isinstance(self.lora_alpha, (int, float)) and math.isfinite(self.lora_alpha) and self.lora_alpha > 0):
            raise ValueError(f"BackboneConfig.lora_alpha must be a finite positive number, got {self.lora_alpha!r}")
        if not 0.0 <= self.lora_dropout < 1.0:
            raise ValueError(f"BackboneConfig.lora_dropout must be in [0, 1), got {self.lora_dropout!r}")
        if self.attention_implementation not in ATTENTION_IMPLEMENTATIONS:
            raise ValueError(f"BackboneConfig.attention_implementation must be one of {ATTENTION_IMPLEMENTATIONS}, "
                             f"got {self.attention_implementation!r}")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"BackboneConfig.compute_dtype must be one of {COMPUTE_DTYPES}, "
                             f"got {self.compute_dtype!r}")
        if self.remat not in REMAT_POLICIES:
            raise ValueError(f"BackboneConfig.remat must be one of {REMAT_POLICIES}, got {self.remat!r}")

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def mlp_dim(self) -> int:
        return int(self.embed_dim * self.mlp_ratio)

    @property
    def patch_start_idx(self) -> int:
        """Index of the first patch token in each frame: after the camera token and the register tokens."""
        return 1 + self.num_register_tokens

    @property
    def lora(self) -> LoRASettings | None:
        return LoRASettings(self.lora_rank, self.lora_alpha, self.lora_dropout) if self.lora_rank else None

    replace = _replace
    to_dict = _to_dict
    from_dict = classmethod(_from_dict)


PRESETS: dict[str, BackboneConfig] = {
    "tiny": BackboneConfig(embed_dim=64, depth=2, num_heads=4, dino_depth=2, dino_num_heads=4),
    "small": BackboneConfig(embed_dim=384, depth=12, num_heads=6, dino_depth=12, dino_num_heads=6),
    "base": BackboneConfig(embed_dim=768, depth=12, num_heads=12, dino_depth=12, dino_num_heads=12),
    "vggt_1b": BackboneConfig(),
}


def preset(name: str, **overrides: Any) -> BackboneConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown backbone size {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name].replace(**overrides)


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """Sizes of one UniPR-3D descriptor head (both heads share them). Defaults are the released model's."""

    num_clusters: int = 64
    cluster_dim: int = 128
    hidden_dim: int = 512  # the 1x1-conv MLPs' hidden width (score and feature MLPs)
    token_hidden_dim: int = 1024  # token pooling: C -> token_hidden_dim -> token_mid_dim, GeM,
    token_mid_dim: int = 512  # then -> token_post_hidden_dim -> token_dim
    token_post_hidden_dim: int = 512
    token_dim: int = 256
    dropout: float = 0.3
    sinkhorn_iters: int = 3

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name != "dropout" and (not isinstance(value, int) or value < 1):
                raise ValueError(f"HeadConfig.{f.name} must be a positive integer, got {value!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"HeadConfig.dropout must be in [0, 1), got {self.dropout!r}")

    replace = _replace
    to_dict = _to_dict
    from_dict = classmethod(_from_dict)


@dataclasses.dataclass(frozen=True)
class UniPR3DConfig:
    """The whole place-recognition model: a VGGT backbone, a 3D head on its last layer, a 2D head on DINOv2."""

    backbone: BackboneConfig = dataclasses.field(default_factory=lambda: BackboneConfig(lora_rank=8))
    heads: HeadConfig = dataclasses.field(default_factory=HeadConfig)

    @property
    def descriptor_dim(self) -> int:
        h = self.heads
        return 2 * h.num_clusters * h.cluster_dim + 3 * h.token_dim

    def replace(self, **changes: Any) -> UniPR3DConfig:
        """Changes backbone fields (`lora_rank=0`) and/or whole parts (`heads=HeadConfig(...)`)."""
        parts = {k: changes.pop(k) for k in ("backbone", "heads") if k in changes}
        backbone = parts.get("backbone", self.backbone)
        return UniPR3DConfig(backbone.replace(**changes) if changes else backbone, parts.get("heads", self.heads))

    def to_dict(self) -> dict[str, Any]:
        return {"backbone": self.backbone.to_dict(), "heads": self.heads.to_dict()}

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "config") -> UniPR3DConfig:
        if set(values) != {"backbone", "heads"}:
            raise ValueError(f"{source}: expected a UniPR-3D config with keys backbone and heads; "
                             f"got keys {sorted(values)}")
        return cls(BackboneConfig.from_dict(dict(values["backbone"]), f"{source}.backbone"),
                   HeadConfig.from_dict(dict(values["heads"]), f"{source}.heads"))


# The small model of the tests, the `:tiny` variants and the demo: every part of the real one, at sizes that train
# on a laptop CPU in minutes. Its backbone is the size of the PyTorch fixtures' tiny aggregator.
TINY_HEADS = HeadConfig(num_clusters=8, cluster_dim=16, hidden_dim=32, token_hidden_dim=32, token_mid_dim=16,
                        token_post_hidden_dim=16, token_dim=16)


def tiny_unipr3d(**backbone_overrides: Any) -> UniPR3DConfig:
    return UniPR3DConfig(preset("tiny", **{"lora_rank": 4, "lora_alpha": 8.0, **backbone_overrides}), TINY_HEADS)


ModelConfig = BackboneConfig | UniPR3DConfig
_KINDS = {"vggt": BackboneConfig, "unipr3d": UniPR3DConfig}


def model_config_to_dict(config: ModelConfig) -> dict[str, Any]:
    """The config with its kind under "model" ("vggt": a backbone alone, "unipr3d": the whole model)."""
    kind = next(k for k, cls in _KINDS.items() if isinstance(config, cls))
    return {"model": kind, **config.to_dict()}


def model_config_from_dict(values: dict[str, Any], source: str) -> ModelConfig:
    values = dict(values)
    kind = values.pop("model", None)
    if kind not in _KINDS:
        raise ValueError(f"{source}: 'model' must be one of {sorted(_KINDS)}, got {kind!r}")
    return _KINDS[kind].from_dict(values, source)
