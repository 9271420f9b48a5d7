"""Weights with NaN or infinite values give NaN descriptors silently; they are refused unless explicitly allowed."""

from __future__ import annotations

import logging

import numpy as np

_log = logging.getLogger(__name__)


class NonFiniteWeights(ValueError):
    """Some tensors hold NaN or infinite values."""


def non_finite_count(array) -> int:
    array = np.asarray(array)
    return int(array.size - np.count_nonzero(np.isfinite(array)))


def check_finite(counts: dict[str, int], source: str, allow: bool = False) -> None:
    """`counts`: non-finite values per tensor name. Raises naming every tensor that has some, or with `allow` logs
    them."""
    bad = {name: n for name, n in counts.items() if n}
    if not bad:
        return
    listed = ", ".join(f"{name} ({n} values)" for name, n in list(bad.items())[:10]) + (" ..." if len(bad) > 10 else "")
    message = f"{source}: {len(bad)} tensor(s) hold NaN or infinite values: {listed}"
    if not allow:
        raise NonFiniteWeights(message + "; allow_non_finite=True (--allow-non-finite) loads them anyway")
    _log.warning("%s (loaded anyway: allow_non_finite=True)", message)
