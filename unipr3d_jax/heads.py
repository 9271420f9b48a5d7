"""UniPR-3D's descriptor heads: GeM token pooling and SALAD-style optimal-transport patch aggregation.

Submodule and parameter names follow the PyTorch `SaladHead` (`patch_score/0`, `register_token_pooling/gem/p`, ...)
so checkpoint keys map one to one. Heads always compute in float32.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from unipr3d_jax.config import HeadConfig
from unipr3d_jax.optimal_transport import aggregate_clusters, cluster_assignment, gem, l2_normalize


class TwoLayerMLP(nn.Module):
    """Linear, dropout, ReLU, Linear; children named "0" and "3" after the PyTorch Sequential's indices."""

    hidden_dim: int
    out_dim: int
    dropout: float

    @nn.compact
    def __call__(self, x, deterministic: bool = True):
        x = nn.Dense(self.hidden_dim, name="0")(x.astype(jnp.float32))
        x = nn.Dropout(self.dropout)(x, deterministic=deterministic)
        return nn.Dense(self.out_dim, name="3")(nn.relu(x))


class GeM(nn.Module):
    eps: float = 1e-6

    @nn.compact
    def __call__(self, x, axis: int, mask=None):
        p = self.param("p", nn.initializers.constant(3.0), (1,))
        return gem(x, p[0], self.eps, axis=axis, mask=mask)


class TokenPooling(nn.Module):
    """(B, N, C) tokens to one unit vector per sequence: MLP, L2, GeM over the N tokens (those where `token_mask`
    (B, N) is True), MLP, L2."""

    hidden_dim: int = 1024
    mid_dim: int = 512
    post_hidden_dim: int = 512
    out_dim: int = 256
    dropout: float = 0.3

    @nn.compact
    def __call__(self, tokens, token_mask=None, deterministic: bool = True):
        x = TwoLayerMLP(self.hidden_dim, self.mid_dim, self.dropout, name="pre_proj")(tokens, deterministic)
        x = GeM(name="gem")(l2_normalize(x), axis=1, mask=None if token_mask is None else token_mask[:, :, None])
        x = TwoLayerMLP(self.post_hidden_dim, self.out_dim, self.dropout, name="post_proj")(x, deterministic)
        return l2_normalize(x)


class SaladHead(nn.Module):
    """Tokens (B, S, 1 + R + P, C) of one sequence each to [patch OT | first-token pooled | register pooled].

    The first token (DINOv2's class token) is pooled only when `use_first_token` (the 2D head); the 3D head drops
    it (VGGT's camera token). Registers and patches of all S frames are pooled and clustered together;
    `frame_mask` (B, S), True for real frames, leaves padded frames out of both.
    """

    config: HeadConfig = HeadConfig()
    patch_start_idx: int = 5
    use_first_token: bool = False

    @nn.compact
    def __call__(self, tokens, frame_mask=None, deterministic: bool = True):
        batch, _, tokens_per_frame, width = tokens.shape
        patches_per_frame = tokens_per_frame - self.patch_start_idx
        c = self.config
        if frame_mask is not None and patches_per_frame <= c.num_clusters:
            raise ValueError(f"with a frame_mask a sequence may be a single frame, whose {patches_per_frame} patch "
                             f"tokens must outnumber the {c.num_clusters} clusters; use larger images")
        tokens = tokens.astype(jnp.float32)
        patches = tokens[:, :, self.patch_start_idx:].reshape(batch, -1, width)  # token index s * P + p
        registers = tokens[:, :, 1:self.patch_start_idx].reshape(batch, -1, width)
        parts = [self._patch_transport(patches, _per_token(frame_mask, patches_per_frame), deterministic)]
        pooling = dict(hidden_dim=c.token_hidden_dim, mid_dim=c.token_mid_dim, post_hidden_dim=c.token_post_hidden_dim,
                       out_dim=c.token_dim, dropout=c.dropout)
        if self.use_first_token:
            parts.append(TokenPooling(**pooling, name="camera_token_pooling")(tokens[:, :, 0], frame_mask,
                                                                              deterministic))
        parts.append(TokenPooling(**pooling, name="register_token_pooling")(
            registers, _per_token(frame_mask, self.patch_start_idx - 1), deterministic))
        return jnp.concatenate(parts, axis=-1)

    def _patch_transport(self, patches, token_mask, deterministic):
        c = self.config
        features = TwoLayerMLP(c.hidden_dim, c.cluster_dim, c.dropout, name="patch_cluster_features")(
            patches, deterministic)  # (B, n, l)
        scores = TwoLayerMLP(c.hidden_dim, c.num_clusters, c.dropout, name="patch_score")(
            patches, deterministic)  # (B, n, m)
        dust_bin = self.param("dust_bin", nn.initializers.constant(1.0), ())
        assignment = cluster_assignment(scores, dust_bin, c.sinkhorn_iters, token_mask)
        self.sow("intermediates", "patch_assignment", assignment)  # (B, m, S * P), for inspecting the heads
        return aggregate_clusters(features, assignment)


def _per_token(frame_mask, tokens_per_frame: int):
    """(B, S) frame mask to (B, S * tokens_per_frame), frame-major like the flattened tokens."""
    return None if frame_mask is None else jnp.repeat(frame_mask, tokens_per_frame, axis=1)
