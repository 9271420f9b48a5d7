"""PCA projections against numpy's SVD of the whole sample, their streamed moments, and their files."""

import dataclasses
import json

import numpy as np
import pytest

from unipr3d_jax.retrieval.projection import (
    FORMAT_VERSION,
    Moments,
    fit_projection,
    load_projection,
    moments_of,
    save_projection,
)


def _sample(count=1500, dim=40, seed=0):
    """Rows with well separated variances along random axes, around a mean far from 0."""
    rng = np.random.default_rng(seed)
    axes, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
    spread = np.geomspace(3.0, 0.05, dim)
    return (10.0 + (rng.normal(size=(count, dim)) * spread) @ axes.T).astype(np.float32)


def _numpy_pca(rows, dim, whiten):
    centred = rows.astype(np.float64) - rows.astype(np.float64).mean(axis=0)
    _, singular, axes = np.linalg.svd(centred, full_matrices=False)
    projected = centred @ axes[:dim].T
    return projected / (singular[:dim] / np.sqrt(len(rows) - 1)) if whiten else projected


def _close_up_to_sign(ours, reference, relative):
    signs = np.sign(np.sum(ours * reference, axis=0))
    np.testing.assert_allclose(ours * signs, reference, rtol=relative, atol=relative * np.abs(reference).max())


@pytest.mark.parametrize("whiten", [False, True])
def test_streamed_projection_matches_numpy_pca(whiten):
    rows = _sample()
    projection = fit_projection(moments_of(rows, chunk_size=256), 12, whiten=whiten, normalize=False)
    assert projection.samples == len(rows) and projection.dim == 12
    _close_up_to_sign(projection(rows), _numpy_pca(rows, 12, whiten), 1e-5)


def test_normalised_projection_is_numpy_pca_scaled_to_unit_rows():
    rows = _sample()
    projected = fit_projection(moments_of(rows, chunk_size=500), 8, whiten=True)(rows)
    reference = _numpy_pca(rows, 8, whiten=True)
    _close_up_to_sign(projected, reference / np.linalg.norm(reference, axis=1, keepdims=True), 1e-5)


def test_moments_of_parts_merge_into_the_moments_of_the_whole():
    rows = _sample(count=900)
    whole = moments_of(rows, chunk_size=900)
    parts = moments_of(rows[:250], chunk_size=100).merge(moments_of(rows[250:], chunk_size=333))
    assert parts.count == whole.count
    np.testing.assert_allclose(parts.mean, whole.mean, rtol=1e-12)
    np.testing.assert_allclose(parts.scatter, whole.scatter, rtol=1e-6, atol=1e-6 * np.abs(whole.scatter).max())
    merged_into_empty = Moments(rows.shape[1]).merge(whole)
    np.testing.assert_array_equal(merged_into_empty.scatter, whole.scatter)


def test_a_saved_projection_reads_back_the_same(tmp_path):
    rows = _sample(count=300)
    projection = fit_projection(moments_of(rows), 6, whiten=True)
    save_projection(projection, tmp_path / "projection.safetensors")
    again = load_projection(tmp_path / "projection.safetensors")
    assert (again.whiten, again.normalize, again.samples, again.dim) == (True, True, 300, 6)
    np.testing.assert_array_equal(again(rows), projection(rows))  # the same arrays through the same code
    assert [p.name for p in tmp_path.iterdir()] == ["projection.safetensors"]


def test_bad_projection_files_and_settings_are_refused(tmp_path):
    from safetensors.numpy import save_file

    rows = _sample(count=30, dim=8)
    with pytest.raises(ValueError, match=r"a 30-dimensional projection needs more than 30|must be in 1\.\.8"):
        fit_projection(moments_of(rows), 30)
    with pytest.raises(ValueError, match="a 8-dimensional projection needs more than 8 sample descriptors"):
        fit_projection(moments_of(rows[:8]), 8)
    flat = np.repeat(rows[:, :1], 8, axis=1)  # one direction of variance
    with pytest.raises(ValueError, match="no variance along 3 of the 4 axes"):
        fit_projection(moments_of(flat), 4, whiten=True)
    with pytest.raises(ValueError, match="NaN or infinite"):
        moments_of(np.where(np.arange(8) == 3, np.nan, rows))
    three = rows[:, :3] @ np.random.default_rng(1).normal(size=(3, 8)).astype(np.float32)  # spans 3 of 8 dimensions
    assert fit_projection(moments_of(three), 3, whiten=True).dim == 3
    with pytest.raises(ValueError, match="no variance along 2 of the 5 axes .* choose 3 dimensions or fewer"):
        fit_projection(moments_of(three), 5, whiten=True)  # float32 noise: ~1e-9 of the first axis's variance
    path = tmp_path / "projection.safetensors"
    save_file({"mean": np.zeros(3, np.float32)}, str(path), metadata={"format": "something else"})
    with pytest.raises(ValueError, match=r"projection.safetensors: not a projection file \(format 'something else'"):
        load_projection(path)
    save_projection(fit_projection(moments_of(rows), 2), path)
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        metadata, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, str(path), metadata=dict(metadata, format_version=str(FORMAT_VERSION + 1)))
    with pytest.raises(ValueError, match=f"projection format version {FORMAT_VERSION + 1}, this version reads"):
        load_projection(path)
    path.write_bytes(b"not safetensors")
    with pytest.raises(ValueError, match="projection.safetensors: not a projection file"):
        load_projection(path)
    whitened = fit_projection(moments_of(rows), 2, whiten=True)
    for damage, why in ((dict(components=np.where(np.arange(8) == 5, np.nan, whitened.components)),
                         "its components hold 2 NaN or infinite values"),
                        (dict(variances=np.array([whitened.variances[0], 0.0])),
                         "it whitens, and 1 of its 2 variances are zero or under 1e-06 of the largest"),
                        (dict(mean=whitened.mean[:5]), r"mean \(5,\), components \(2, 8\)")):
        save_projection(dataclasses.replace(whitened, **damage), path)
        with pytest.raises(ValueError, match=f"projection.safetensors: not a usable projection: {why}"):
            load_projection(path)
    with pytest.raises(ValueError, match=r"takes \(N, 8\) descriptors, got \(2, 5\)"):
        fit_projection(moments_of(rows), 2)(np.zeros((2, 5)))
    assert json.loads(metadata["settings"])["samples"] == 30
