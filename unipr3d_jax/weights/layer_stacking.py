"""Between the two parameter layouts of the aggregator: one subtree per block (`frame_blocks_{i}`,
`global_blocks_{i}`, as the PyTorch checkpoints and the converted directories have them) and the scanned layout
(`layer_pairs/frame_block`, `layer_pairs/global_block`, every leaf stacked along a leading layer axis)."""

from __future__ import annotations

import re

import jax.numpy as jnp

PAIRS = "layer_pairs"
_PER_LAYER = re.compile(r"(frame|global)_blocks_(\d+)$")


def _aggregator_scopes(variables: dict):
    """(collection, dict holding the aggregator's blocks) for a backbone's or a UniPR-3D model's variables."""
    for collection, tree in variables.items():
        yield collection, tree["aggregator"] if "aggregator" in tree else tree


def stack_layers(variables: dict, depth: int) -> dict:
    """Per-block variables to the scanned layout (a new tree; other entries are shared)."""
    out = {}
    for collection, scope in _aggregator_scopes(variables):
        blocks = {k: v for k, v in scope.items() if _PER_LAYER.match(k)}
        if not blocks:  # e.g. a collection without aggregator blocks
            out[collection] = variables[collection]
            continue
        found = sorted({int(_PER_LAYER.match(k).group(2)) for k in blocks})
        if found != list(range(depth)):
            raise ValueError(f"{collection}: expected aggregator blocks 0..{depth - 1}, found {found}")
        stacked = {f"{kind}_block": _stack([scope[f"{kind}_blocks_{i}"] for i in range(depth)])
                   for kind in ("frame", "global")}
        rest = {k: v for k, v in scope.items() if k not in blocks}
        out[collection] = _replace_scope(variables[collection], {**rest, PAIRS: stacked})
    return out


def unstack_layers(variables: dict) -> dict:
    """The scanned layout back to one subtree per block."""
    out = {}
    for collection, scope in _aggregator_scopes(variables):
        if PAIRS not in scope:
            out[collection] = variables[collection]
            continue
        pairs = scope[PAIRS]
        depth = _leading_size(pairs)
        per_layer = {f"{kind}_blocks_{i}": _index(pairs[f"{kind}_block"], i)
                     for i in range(depth) for kind in ("frame", "global")}
        rest = {k: v for k, v in scope.items() if k != PAIRS}
        out[collection] = _replace_scope(variables[collection], {**rest, **per_layer})
    return out


def _replace_scope(tree: dict, scope: dict) -> dict:
    return {**tree, "aggregator": scope} if "aggregator" in tree else scope


def _stack(trees: list):
    if isinstance(trees[0], dict):
        return {k: _stack([t[k] for t in trees]) for k in trees[0]}
    return jnp.stack(trees)


def _index(tree, i: int):
    return {k: _index(v, i) for k, v in tree.items()} if isinstance(tree, dict) else tree[i]


def _leading_size(tree) -> int:
    while isinstance(tree, dict):
        tree = next(iter(tree.values()))
    return tree.shape[0]
