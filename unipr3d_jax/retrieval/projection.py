"""Compact descriptors: a PCA projection (optionally whitened, then L2-normalised) fitted on a sample of
descriptors streamed chunk by chunk, and stored as a versioned safetensors file beside a model or an index.

The sample's covariance is accumulated as count, mean and scatter (the sum of outer products of deviations from
the mean), chunk by chunk, and chunks or processes are combined exactly (Chan, Golub and LeVeque's pairwise update),
so a sample larger than memory fits and each chunk is centred on its own mean (no cancellation of a large mean in
float32). Each chunk's scatter is one float32 matrix product on the default device at full precision, added into
float64 on the host; the axes are the float64 eigenvectors of the covariance.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from unipr3d_jax.locations import atomic_write, local_file, location
from unipr3d_jax.retrieval.store import open_store, read_chunks

FORMAT = "unipr3d-projection"
FORMAT_VERSION = 1
# Whitening divides by the square root of each axis's variance: an axis with less than this fraction of the first
# axis's variance is noise of a sample that spans fewer dimensions (float32 scatter leaves ~1e-9 there), not data.
MIN_WHITENED_VARIANCE = 1e-6


@dataclasses.dataclass(frozen=True)
class Projection:
    """x -> (x - mean) @ components.T, divided by the square root of each axis's variance when `whiten`, then
    L2-normalised when `normalize` (so squared L2 distances of projected descriptors lie in [0, 4] as the full
    descriptor's do). `components` (dim, input_dim) are unit axes by decreasing variance `variances`."""

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    whiten: bool
    normalize: bool = True
    samples: int = 0

    @property
    def dim(self) -> int:
        return len(self.components)

    @property
    def input_dim(self) -> int:
        return self.components.shape[1]

    def __call__(self, descriptors) -> np.ndarray:
        descriptors = np.asarray(descriptors, np.float32)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.input_dim:
            raise ValueError(f"the projection takes (N, {self.input_dim}) descriptors, got {descriptors.shape}")
        projected = (descriptors - self.mean.astype(np.float32)) @ self.components.T.astype(np.float32)
        if self.whiten:
            projected /= np.sqrt(self.variances).astype(np.float32)
        if self.normalize:
            projected /= np.maximum(np.linalg.norm(projected, axis=1, keepdims=True), np.float32(1e-12))
        return projected


class Moments:
    """Count, mean (float64) and scatter (float64, dim x dim) of the rows added so far."""

    def __init__(self, dim: int):
        self.count, self.mean, self.scatter = 0, np.zeros(dim), np.zeros((dim, dim))

    def add(self, rows) -> "Moments":
        rows = np.asarray(rows)
        if rows.ndim != 2 or rows.shape[1] != len(self.mean):
            raise ValueError(f"moments of {len(self.mean)}-dimensional rows, got {rows.shape}")
        if not np.isfinite(rows).all():
            raise ValueError("a projection cannot be fitted on rows holding NaN or infinite values")
        chunk = Moments(len(self.mean))
        chunk.count, chunk.mean = len(rows), rows.mean(axis=0, dtype=np.float64)
        chunk.scatter = np.asarray(_scatter(jnp.asarray((rows - chunk.mean).astype(np.float32))), np.float64)
        return self.merge(chunk)

    def merge(self, other: "Moments") -> "Moments":
        """Adds another set's moments (a chunk, or another process's rows)."""
        total = self.count + other.count
        if other.count:
            delta = other.mean - self.mean
            self.scatter += other.scatter + np.outer(delta, delta) * (self.count * other.count / total)
            self.mean += delta * (other.count / total)
            self.count = total
        return self


@jax.jit
def _scatter(centred):
    return jnp.matmul(centred.T, centred, precision=jax.lax.Precision.HIGHEST)


def moments_of(descriptors, chunk_size: int = 4096) -> Moments:
    """The moments of an (N, D) array-like (a memory-mapped store is read chunk by chunk)."""
    moments = Moments(np.shape(descriptors)[1])
    for _, rows in read_chunks(descriptors, chunk_size):
        moments.add(rows)
    return moments


def fit_projection(moments: Moments, dim: int, whiten: bool = False, normalize: bool = True) -> Projection:
    """The PCA projection onto the `dim` axes of largest variance of the sample these moments describe."""
    input_dim = len(moments.mean)
    if not isinstance(dim, (int, np.integer)) or not 0 < dim <= input_dim:
        raise ValueError(f"projection dimension must be in 1..{input_dim} (the descriptor's), got {dim!r}")
    if moments.count <= dim:
        raise ValueError(f"a {dim}-dimensional projection needs more than {dim} sample descriptors (a sample of "
                         f"{moments.count} spans at most {max(moments.count - 1, 0)} dimensions)")
    variances, axes = np.linalg.eigh(moments.scatter / (moments.count - 1))
    order = np.argsort(variances)[::-1][:dim]
    variances, axes = variances[order], axes[:, order].T
    flat = int((variances <= MIN_WHITENED_VARIANCE * variances[0]).sum())
    if whiten and flat:
        raise ValueError(f"the sample has (almost) no variance along {flat} of the {dim} axes (under "
                         f"{MIN_WHITENED_VARIANCE:g} of the first axis's): whitening would amplify noise; choose "
                         f"{dim - flat} dimensions or fewer")
    # One sign per axis, independent of the eigensolver: its largest coefficient is positive.
    axes *= np.sign(axes[np.arange(dim), np.abs(axes).argmax(axis=1)])[:, None]
    return Projection(moments.mean.astype(np.float32), axes.astype(np.float32), variances, whiten, normalize,
                      moments.count)


def save_projection(projection: Projection, path: str | os.PathLike) -> None:
    """Writes the projection atomically (`locations.atomic_write`)."""
    from safetensors.numpy import save

    path = location(path, "projection")
    metadata = {"format": FORMAT, "format_version": str(FORMAT_VERSION),
                "settings": json.dumps({"whiten": projection.whiten, "normalize": projection.normalize,
                                        "samples": projection.samples})}
    tensors = {"mean": projection.mean, "components": projection.components,
               "variances": np.asarray(projection.variances, np.float64)}
    atomic_write(path, lambda f: f.write(save(tensors, metadata=metadata)))


def load_projection(path: str | os.PathLike) -> Projection:
    from safetensors import SafetensorError, safe_open

    path = location(path, "projection")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no projection file there")
    try:
        with local_file(path) as local, safe_open(str(local), framework="numpy") as f:
            metadata = f.metadata() or {}
            tensors = {key: f.get_tensor(key) for key in f.keys()}
    except SafetensorError as error:
        raise ValueError(f"{path}: not a projection file ({error})") from None
    if metadata.get("format") != FORMAT:
        raise ValueError(f"{path}: not a projection file (format {metadata.get('format')!r}, expected {FORMAT!r})")
    if metadata.get("format_version") != str(FORMAT_VERSION):
        raise ValueError(f"{path}: projection format version {metadata.get('format_version')}, this version reads "
                         f"{FORMAT_VERSION}")
    missing = {"mean", "components", "variances"} - set(tensors)
    if missing:
        raise ValueError(f"{path}: projection lacks {sorted(missing)}")
    try:
        settings = json.loads(metadata["settings"])
        whiten, normalize, samples = bool(settings["whiten"]), bool(settings["normalize"]), int(settings["samples"])
    except (KeyError, TypeError, ValueError) as error:  # ValueError: JSONDecodeError and int()
        raise ValueError(f"{path}: projection metadata 'settings' is missing or unreadable ({error!r}); expected "
                         "JSON with whiten, normalize and samples (fit the projection again)") from None
    projection = Projection(tensors["mean"], tensors["components"], tensors["variances"], whiten, normalize, samples)
    problem = _unusable(projection)
    if problem:
        raise ValueError(f"{path}: not a usable projection: {problem}")
    return projection


def _unusable(projection: Projection) -> str:
    """Why a loaded projection would give wrong descriptors (non-finite ones, say), or ""."""
    mean, components, variances = projection.mean, projection.components, np.asarray(projection.variances)
    if mean.ndim != 1 or components.ndim != 2 or components.shape[1] != len(mean) or variances.shape != (
            len(components),):
        return (f"mean {mean.shape}, components {components.shape} and variances {variances.shape} do not fit "
                "together")
    for name, array in (("mean", mean), ("components", components), ("variances", variances)):
        if not np.isfinite(array).all():
            return f"its {name} hold {int((~np.isfinite(array)).sum())} NaN or infinite values"
    if projection.whiten and not (variances > MIN_WHITENED_VARIANCE * variances.max(initial=0.0)).all():
        return (f"it whitens, and {int((variances <= MIN_WHITENED_VARIANCE * variances.max(initial=0.0)).sum())} of "
                f"its {len(variances)} variances are zero or under {MIN_WHITENED_VARIANCE:g} of the largest")
    return ""


@dataclasses.dataclass(frozen=True)
class ProjectionSettings:
    """`dim`: PCA to this many dimensions (0: the full descriptors), whitened with `whiten`, L2-normalised with
    `normalize` (as NetVLAD does after PCA whitening; off, squared distances are those of the kept axes, the full
    descriptor's as the axes left out carry less), fitted on `fit`: "database" (the searched database) or a `.npy`
    file of descriptors (a training set's, say). `file`: a projection fitted earlier instead (its dimension,
    whitening and normalisation are its own)."""

    dim: int = 0
    whiten: bool = False
    normalize: bool = True
    fit: str = "database"
    file: str = ""

    @property
    def enabled(self) -> bool:
        return bool(self.dim or self.file)

    def problems(self) -> list[str]:
        found = []
        if isinstance(self.dim, bool) or not isinstance(self.dim, int) or self.dim < 0:
            found.append(f"projection.dim: must be a number of dimensions (0: none), got {self.dim!r}")
        if self.file and self.dim:
            found.append("projection.file: a fitted projection has its own dimension; set projection.dim=0 with it")
        for key in ("whiten", "normalize"):
            if not isinstance(getattr(self, key), bool):
                found.append(f"projection.{key}: must be True or False, got {getattr(self, key)!r}")
        if self.fit != "database" and not str(self.fit).endswith(".npy"):
            found.append(f"projection.fit: 'database' or a .npy file of descriptors, got {self.fit!r}")
        return found

    @property
    def fits_database(self) -> bool:
        return bool(self.dim) and not self.file and self.fit == "database"

    def projection(self, database, chunk_size: int = 4096) -> Projection | None:
        """The projection these settings ask for (None for the full descriptors); `database` (its rows, or their
        `Moments`) is the sample for fit="database"."""
        if self.file:
            return load_projection(self.file)
        if not self.dim:
            return None
        sample = database if self.fit == "database" else _descriptor_file(Path(self.fit))
        moments = sample if isinstance(sample, Moments) else moments_of(sample, chunk_size)
        return fit_projection(moments, self.dim, self.whiten, self.normalize)


def _descriptor_file(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"projection.fit: {path}: no descriptor file there")
    rows = np.load(path, mmap_mode="r")
    if rows.ndim != 2:
        raise ValueError(f"projection.fit: {path}: expected (N, D) descriptors, got shape {rows.shape}")
    return rows


def project_rows(rows, projection: Projection, path: str | os.PathLike | None = None,
                 chunk_size: int = 65536) -> np.ndarray:
    """`projection` of every row, chunk by chunk: in memory, or written to a float32 store at `path` (returned
    memory-mapped)."""
    if path is None:
        return np.concatenate([projection(chunk) for _, chunk in read_chunks(rows, chunk_size)] or
                              [np.zeros((0, projection.dim), np.float32)])
    store = open_store(path, len(rows), projection.dim)
    for _, chunk in read_chunks(rows, chunk_size):
        store.append(projection(chunk))
    return store.close()
