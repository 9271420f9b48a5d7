"""The training losses against the reference's outputs (unipr3d_loss*: UniPR-3D's scripts; msloss*: SALAD's)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from unipr3d_jax.losses import (
    mined_multi_similarity_loss,
    multi_similarity_loss,
    multi_similarity_mine,
    semi_hard_triplet_loss,
)

TOL = 1e-6


@pytest.fixture(scope="module")
def unipr3d(fixtures_dir):
    return load_file(fixtures_dir / "unipr3d_loss.safetensors")


@pytest.fixture(scope="module")
def salad(fixtures_dir):
    return load_file(fixtures_dir / "msloss.safetensors")


def test_semi_hard_triplet_matches_reference(unipr3d):
    descriptors = jnp.asarray(unipr3d["mf.descriptors"])
    (loss, details), grad = jax.jit(jax.value_and_grad(lambda d: semi_hard_triplet_loss(d, 2, 0.1), has_aux=True))(
        descriptors)
    np.testing.assert_allclose(loss, unipr3d["mf.online_semi_hard.loss"][0], atol=TOL)
    np.testing.assert_allclose(details["per_query"], unipr3d["mf.online_semi_hard.per_query_loss"], atol=TOL)
    np.testing.assert_allclose(details["dist_pos"], unipr3d["mf.online_semi_hard.dist_pos"], atol=TOL)
    np.testing.assert_allclose(details["dist_neg"], unipr3d["mf.online_semi_hard.dist_neg"], atol=TOL)
    np.testing.assert_allclose(grad, unipr3d["mf.online_semi_hard.grad_descriptors"], atol=TOL)
    # The three cases the fixture was built for: semi-hard found, hard fallback with loss, fallback with none.
    assert details["semi_hard_found"].tolist() == [True, False, False]
    assert float(details["per_query"][2]) == 0.0 and float(details["per_query"][1]) > 1.0


def test_semi_hard_triplet_rejects_a_batch_without_negatives():
    with pytest.raises(ValueError, match="positives"):
        semi_hard_triplet_loss(jnp.zeros((2, 3, 4)), num_positives=2)


def test_identical_query_and_positive_give_finite_gradients():
    x = jax.random.normal(jax.random.key(0), (1, 5, 8))
    x = x.at[:, 1].set(x[:, 0]).at[:, 2].set(x[:, 0])
    grad = jax.jit(jax.grad(lambda d: semi_hard_triplet_loss(d)[0]))(x)
    assert np.isfinite(np.asarray(grad)).all()


def _pairs(mask):
    return set(zip(*np.nonzero(np.asarray(mask))))


@pytest.mark.parametrize("source, prefix, mined", [("unipr3d", "sf.", "sf.miner."), ("salad", "ms.", "ms.mined.")])
def test_multi_similarity_miner_selects_the_reference_pairs(request, source, prefix, mined):
    data = request.getfixturevalue(source)
    embeddings = data[prefix + ("descriptors" if source == "unipr3d" else "embeddings")]
    positive, negative = multi_similarity_mine(jnp.asarray(embeddings), jnp.asarray(data[prefix + "labels"]), 0.1)
    assert _pairs(positive) == set(zip(data[mined + "a1"], data[mined + "p"]))
    assert _pairs(negative) == set(zip(data[mined + "a2"], data[mined + "n"]))


def test_multi_similarity_loss_matches_pytorch_metric_learning(unipr3d, salad):
    cases = [(unipr3d["sf.descriptors"], unipr3d["sf.labels"], "sf.ms_loss", unipr3d),
             (salad["ms.embeddings"], salad["ms.labels"], "ms", salad),
             (salad["ms.embeddings_scaled"], salad["ms.labels"], "ms_scaled", salad)]
    for embeddings, labels, name, data in cases:
        loss_and_grad = jax.jit(jax.value_and_grad(lambda e: mined_multi_similarity_loss(e, jnp.asarray(labels))[0]))
        loss, grad = loss_and_grad(jnp.asarray(embeddings))
        reference_loss = data[name + ".loss"] if name.startswith("sf") else data[
            "ms.loss" + name.removeprefix("ms")]
        reference_grad = data[name + ".grad_descriptors"] if name.startswith("sf") else data[
            "ms.grad" + name.removeprefix("ms")]
        np.testing.assert_allclose(loss, reference_loss[0], atol=TOL, err_msg=name)
        np.testing.assert_allclose(grad, reference_grad, atol=TOL, err_msg=name)


def test_multi_similarity_loss_without_miner_uses_all_pairs(unipr3d, salad):
    for embeddings, labels, loss_key, grad_key, data in [
            ("sf.descriptors", "sf.labels", "sf.ms_loss_all_pairs.loss", "sf.ms_loss_all_pairs.grad_descriptors",
             unipr3d),
            ("ms.embeddings", "ms.labels", "ms.loss_all_pairs", "ms.grad_all_pairs", salad)]:
        loss, grad = jax.value_and_grad(multi_similarity_loss)(jnp.asarray(data[embeddings]),
                                                               jnp.asarray(data[labels]))
        np.testing.assert_allclose(loss, data[loss_key][0], atol=TOL)
        np.testing.assert_allclose(grad, data[grad_key], atol=TOL)


def test_batch_accuracy_is_the_reference_statistic(unipr3d, salad):
    _, details = mined_multi_similarity_loss(jnp.asarray(unipr3d["sf.descriptors"]), jnp.asarray(unipr3d["sf.labels"]))
    assert float(details["batch_acc"]) == pytest.approx(0.20833333333333337)
    _, details = mined_multi_similarity_loss(jnp.asarray(salad["ms.embeddings"]), jnp.asarray(salad["ms.labels"]))
    assert float(details["batch_acc"]) == pytest.approx(0.375)
    assert int(details["mined_positive_pairs"]) == 22 and int(details["mined_negative_pairs"]) == 51


def test_non_finite_descriptors_give_a_non_finite_loss():
    x = np.array(jax.random.normal(jax.random.key(0), (2, 5, 8)))
    x[1, 0, 3] = np.nan
    assert np.isnan(float(semi_hard_triplet_loss(jnp.asarray(x))[0]))
