"""Low-rank adapters (LoRA) kept in their own variable collection, beside frozen base weights.

A `LoRADense` with an active adapter computes x @ kernel + bias + dropout(x) @ lora_A @ lora_B * alpha / rank, the
update the reference's loralib layers add. The base `kernel`/`bias` live in "params" and `lora_A` (in, rank) /
`lora_B` (rank, out) in "lora", so training can differentiate the adapters alone and `fold_adapters` can merge them in.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import traverse_util

LORA_COLLECTION = "lora"


@dataclasses.dataclass(frozen=True)
class LoRASettings:
    rank: int
    alpha: float
    dropout: float = 0.0

    @property
    def scaling(self) -> float:
        return self.alpha / self.rank


def _lora_a_init(key, shape):
    # loralib: kaiming-uniform with a = sqrt(5) over fan_in = in_features, i.e. U(-1/sqrt(in), 1/sqrt(in)).
    bound = 1.0 / math.sqrt(shape[0])
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


class LoRADense(nn.Module):
    """A Linear layer whose parameters map one to one onto PyTorch's `weight`/`bias` (and loralib's adapters).

    `lora` None is a plain Dense. Otherwise the adapter runs when the model's variables hold the "lora"
    collection; the caller decides that once for the whole model and passes `lora` accordingly.
    """

    features: int
    lora: LoRASettings | None = None
    dtype: jnp.dtype = jnp.float32  # of the matmul inputs and the output; parameters stay float32

    @nn.compact
    def __call__(self, x, deterministic: bool = True):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        x = x.astype(self.dtype)
        y = jnp.dot(x, kernel.astype(self.dtype)) + bias.astype(self.dtype)
        if self.lora is None:
            return y
        rank = self.lora.rank
        lora_a = self.variable(LORA_COLLECTION, "lora_A", lambda: _lora_a_init(self.make_rng("params"),
                                                                               (x.shape[-1], rank))).value
        lora_b = self.variable(LORA_COLLECTION, "lora_B", lambda: jnp.zeros((rank, self.features))).value
        h = nn.Dropout(self.lora.dropout)(x, deterministic=deterministic)
        return y + jnp.dot(jnp.dot(h, lora_a.astype(self.dtype)), lora_b.astype(self.dtype)) * self.lora.scaling


def lora_is_active(module: nn.Module, rank: int) -> bool:
    """Whether a model with adapters of this rank runs them: always at init, else iff "lora" variables are given."""
    present = LORA_COLLECTION in module.variables
    if rank == 0 and present:
        raise ValueError(f"the variables hold a {LORA_COLLECTION!r} collection but the model was built with "
                         "lora_rank=0; build it with the adapters' rank or drop the collection")
    return rank > 0 and (module.is_initializing() or present)


def fold_adapters(variables: dict, scaling: float) -> dict:
    """Folds every adapter into its base kernel (kernel + lora_A @ lora_B * scaling) and drops the "lora"
    collection; the same model then gives the same outputs from the base weights alone."""
    if LORA_COLLECTION not in variables:
        raise ValueError(f"no {LORA_COLLECTION!r} collection in the variables: nothing to merge")
    params = traverse_util.flatten_dict(variables["params"])
    adapters = traverse_util.flatten_dict(variables[LORA_COLLECTION])
    for path in {p[:-1] for p in adapters}:
        kernel_path = path + ("kernel",)
        if kernel_path not in params or path + ("lora_A",) not in adapters or path + ("lora_B",) not in adapters:
            raise ValueError(f"adapter {'/'.join(path)} has no matching base kernel or is missing lora_A/lora_B")
        # Full float32 products wherever the arrays are (a TPU's default precision would round them to bfloat16)
        delta = jnp.matmul(adapters[path + ("lora_A",)], adapters[path + ("lora_B",)],
                           precision=jax.lax.Precision.HIGHEST)
        params[kernel_path] = params[kernel_path] + delta * scaling
    merged = {k: v for k, v in variables.items() if k != LORA_COLLECTION}
    merged["params"] = traverse_util.unflatten_dict(params)
    return merged
