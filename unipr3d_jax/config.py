"""Backbone sizes. One dataclass builds VGGT-1B and the tiny test models alike."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

ATTENTION_IMPLEMENTATIONS = (None, "xla", "cudnn")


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
    attention_implementation: str | None = None  # None lets JAX choose; "xla" or "cudnn" force one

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
        if self.attention_implementation not in ATTENTION_IMPLEMENTATIONS:
            raise ValueError(f"BackboneConfig.attention_implementation must be one of {ATTENTION_IMPLEMENTATIONS}, "
                             f"got {self.attention_implementation!r}")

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

    def replace(self, **changes: Any) -> "BackboneConfig":
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise TypeError(f"unknown BackboneConfig field(s) {unknown}; known: "
                            f"{[f.name for f in dataclasses.fields(self)]}")
        return dataclasses.replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "config") -> "BackboneConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"{source}: unknown backbone config key(s) {unknown}; known: {sorted(known)}")
        return cls(**values)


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
