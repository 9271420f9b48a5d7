"""The train step: a pure function of (state, batch) compiled once, with the batch split over the mesh's "data"
axis and, optionally, the larger weights split over its "model" axis (`unipr3d_jax.sharding`; XLA inserts the
gradient reductions).

A micro-batch whose loss or gradients are not finite changes nothing but the step count and the RNG: it is
counted in `bad_streak` (consecutive) and `skipped` (total), and the loop decides when to stop.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import flax.struct
import jax
import jax.numpy as jnp
import optax

from unipr3d_jax.losses import mined_multi_similarity_loss, semi_hard_triplet_loss
from unipr3d_jax.sharding import batch_sharding, replicated, traced_on, tree_sharding
from unipr3d_jax.training.optimizer import merge_variables, split_variables

LOSSES = ("semi_hard_triplet", "multi_similarity")


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # micro-batches consumed, including skipped ones
    variables: dict  # the whole model: {"params": ..., "lora": ...}
    opt_state: optax.MultiStepsState  # over the trainable part of `variables` only
    rng: jax.Array  # raw uint32 key; a fresh dropout key is split off every step
    bad_streak: jax.Array  # consecutive non-finite micro-batches
    skipped: jax.Array  # all non-finite micro-batches so far


def loss_function(config, num_positives: int) -> Callable:
    """(descriptors (B * N, D), batch) -> (loss, metrics) for the configured loss."""
    if config.name == "semi_hard_triplet":
        def triplet(descriptors, batch):
            b, n = batch["images"].shape[:2]
            loss, details = semi_hard_triplet_loss(descriptors.reshape(b, n, -1), num_positives, config.margin)
            return loss, {"semi_hard_fraction": jnp.mean(details["semi_hard_found"].astype(jnp.float32)),
                          "active_fraction": jnp.mean((details["per_query"] > 0).astype(jnp.float32))}
        return triplet
    if config.name == "multi_similarity":
        def multi_similarity(descriptors, batch):
            loss, details = mined_multi_similarity_loss(descriptors, batch["labels"].reshape(-1), config.epsilon,
                                                        config.alpha, config.beta, config.base)
            return loss, {"batch_acc": details["batch_acc"]}
        return multi_similarity
    raise ValueError(f"loss.name must be one of {LOSSES}, got {config.name!r}")


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def train_step(state: TrainState, batch: dict, *, model, loss_fn, optimizer, paths) -> tuple[TrainState, dict]:
    """One micro-batch: images (B, N, S, H, W, 3) -> B * N descriptors -> loss -> accumulated AdamW update."""
    rng, dropout_rng = jax.random.split(state.rng)
    trainable, frozen = split_variables(state.variables, paths)
    images = batch["images"]
    b, n = images.shape[:2]

    def loss_of(trainable):
        descriptors = model.apply(merge_variables(trainable, frozen), images.reshape((b * n,) + images.shape[2:]),
                                  deterministic=False, rngs={"dropout": dropout_rng})
        return loss_fn(descriptors, batch)

    (loss, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(trainable)
    finite = jnp.isfinite(loss) & _all_finite(grads)
    updates, opt_state = optimizer.update(grads, state.opt_state, trainable)
    updated = optax.apply_updates(trainable, updates)
    keep = functools.partial(jax.tree.map, lambda new, old: jnp.where(finite, new, old))
    new_state = TrainState(
        step=state.step + 1,
        variables=merge_variables(keep(updated, trainable), frozen),
        opt_state=keep(opt_state, state.opt_state),
        rng=rng,
        bad_streak=jnp.where(finite, 0, state.bad_streak + 1),
        skipped=state.skipped + (~finite).astype(jnp.int32),
    )
    metrics = dict(metrics, loss=loss, finite=finite, grad_norm=optax.tree.norm(grads),
                   optimizer_step=new_state.opt_state.gradient_step, bad_streak=new_state.bad_streak,
                   skipped=new_state.skipped)
    return new_state, metrics


def compile_train_step(mesh, state: TrainState, **static) -> Callable:
    """`train_step` under jit with the state's sharding kept across steps and its buffers donated."""
    shardings = tree_sharding(mesh, state)
    return jax.jit(traced_on(mesh, functools.partial(train_step, **static)),
                   in_shardings=(shardings, batch_sharding(mesh)), out_shardings=(shardings, replicated(mesh)),
                   donate_argnums=0)


def new_state(variables: dict, optimizer, paths, seed: int) -> TrainState:
    """The step-0 state (pure: put it on the mesh with `sharding.put_on_mesh`)."""
    trainable, _ = split_variables(variables, paths)
    return TrainState(step=jnp.zeros((), jnp.int32), variables=variables, opt_state=optimizer.init(trainable),
                      rng=jax.random.PRNGKey(seed), bad_streak=jnp.zeros((), jnp.int32),
                      skipped=jnp.zeros((), jnp.int32))
