"""Sinkhorn and GeM against SALAD's PyTorch outputs (tests/fixtures/salad_tiny.*, gem_tiny.*)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from unipr3d_jax.optimal_transport import (
    aggregate_clusters,
    cluster_assignment,
    dustbin_marginals,
    gem,
    l2_normalize,
    log_sinkhorn,
    matching_log_probs,
)

BOUND = 2e-5


@pytest.fixture(scope="module")
def salad(fixtures_dir):
    return load_file(fixtures_dir / "salad_tiny.safetensors")


def test_marginals(salad):
    log_a, log_b = dustbin_marginals(8, np.full(3, 20), 20)
    np.testing.assert_allclose(log_a, salad["out.log_a"], atol=1e-6)
    np.testing.assert_allclose(log_b, salad["out.log_b"], atol=1e-6)


@pytest.mark.parametrize("iters, expected", [(3, "out.log_otp_iters3")])
def test_raw_solver(salad, iters, expected):
    ours = log_sinkhorn(salad["out.log_a"], salad["out.log_b"], salad["out.S_aug"], num_iters=iters)
    np.testing.assert_allclose(ours, salad[expected], atol=BOUND, rtol=0)


@pytest.mark.parametrize("iters, expected", [(3, "out.log_P"), (20, "out.log_P_iters20")])
def test_matching_probs(salad, iters, expected):
    ours = matching_log_probs(salad["out.scores"], salad["param.dust_bin"], num_iters=iters)
    np.testing.assert_allclose(ours, salad[expected], atol=BOUND, rtol=0)


def test_assignment_probabilities(salad):
    ours = np.exp(matching_log_probs(salad["out.scores"], salad["param.dust_bin"])[:, :-1])
    np.testing.assert_allclose(ours, salad["out.assign_probs"], atol=BOUND, rtol=0)


def test_columns_are_exact_and_rows_converge(salad):
    log_a, log_b = dustbin_marginals(8, np.full(3, 20), 20)
    scores = salad["out.S_aug"]
    row_errors = []
    for iters in (1, 3, 20, 100):
        plan = np.exp(np.asarray(log_sinkhorn(log_a, log_b, scores, num_iters=iters), np.float64))
        np.testing.assert_allclose(plan.sum(axis=1), np.exp(log_b), rtol=1e-5)
        row_errors.append(np.abs(plan.sum(axis=2) - np.exp(log_a)).max())
    assert row_errors[0] > row_errors[1] > row_errors[2] >= 0 and row_errors[3] < 1e-6


def test_extreme_scores_stay_finite_and_differentiable():
    scores = np.random.default_rng(0).normal(size=(2, 8, 20)).astype(np.float32) * 1e4
    value, grad = jax.value_and_grad(lambda s: matching_log_probs(s, 1.0).max())(scores)
    assert np.isfinite(value) and np.isfinite(grad).all()


def test_too_few_tokens_is_an_error():
    with pytest.raises(ValueError, match="more tokens than clusters"):
        matching_log_probs(np.zeros((1, 8, 8), np.float32), 1.0)


@pytest.mark.parametrize("suffix", ["", "_positive"])
def test_gem(fixtures_dir, suffix):
    data = load_file(fixtures_dir / "gem_tiny.safetensors")
    x = data[f"input.x{suffix}"]  # (B, C, H, W): pool over the H*W positions
    tokens = x.reshape(x.shape[0], x.shape[1], -1).transpose(0, 2, 1)
    ours = l2_normalize(gem(tokens, data["param.p"][0], axis=1))
    np.testing.assert_allclose(ours, data[f"out.descriptor{suffix}"], atol=1e-6, rtol=0)


@pytest.fixture(scope="module")
def heads_golden(fixtures_dir):
    return load_file(fixtures_dir / "unipr3d_heads.safetensors")


@pytest.mark.parametrize("case", ["ot_n_gg_m", "ot_b1", "ot_n_eq_m_plus_1", "ot_real_m64"])
def test_unipr3d_sinkhorn_cases_with_gradients(heads_golden, case):
    g = {k[len(case) + 1:]: v for k, v in heads_golden.items() if k.startswith(case + ".")}

    def weighted(scores, dust_bin):
        return (matching_log_probs(scores, dust_bin) * g["grad_weights"]).sum()

    np.testing.assert_allclose(matching_log_probs(g["scores"], g["dust_bin"]), g["log_P"], atol=BOUND, rtol=0)
    grad_scores, grad_dust_bin = jax.grad(weighted, argnums=(0, 1))(g["scores"], g["dust_bin"])
    np.testing.assert_allclose(grad_scores, g["grad_scores"], atol=BOUND, rtol=0)
    # The dust_bin gradient is a sum of many cancelling terms (its exact value is near zero): both float32 results
    # carry rounding proportional to the total weight magnitude, not to the tiny result.
    cancellation = 1e-7 * np.abs(g["grad_weights"]).sum()
    np.testing.assert_allclose(grad_dust_bin, g["grad_dust_bin"], atol=max(BOUND, cancellation), rtol=0)


@pytest.mark.parametrize("iters, reg, expected", [(3, 1.0, "out_iters3_reg1"), (20, 0.5, "out_iters20_reg0.5")])
def test_unipr3d_raw_solver(heads_golden, iters, reg, expected):
    ours = log_sinkhorn(heads_golden["otp.log_a"], heads_golden["otp.log_b"], heads_golden["otp.M"], iters, reg)
    np.testing.assert_allclose(ours, heads_golden[f"otp.{expected}"], atol=BOUND, rtol=0)


@pytest.mark.parametrize("valid", [9, 13, 19])
def test_masked_tokens_give_the_problem_of_the_real_tokens_alone(salad, valid):
    scores, dust_bin = salad["out.scores"], salad["param.dust_bin"]
    order = np.random.default_rng(valid).permutation(20)  # real tokens need not be contiguous
    mask = np.zeros((3, 20), bool)
    mask[:, order[:valid]] = True
    padded = matching_log_probs(np.where(mask[:, None], scores, 1e3), dust_bin, token_mask=mask)
    alone = matching_log_probs(scores[:, :, np.sort(order[:valid])], dust_bin)
    np.testing.assert_allclose(np.asarray(padded)[:, :, np.sort(order[:valid])], alone, atol=1e-6, rtol=0)
    assert np.exp(np.asarray(padded)[:, :, ~mask[0]]).max() == 0.0
    grad = jax.grad(lambda s: jnp.exp(matching_log_probs(s, dust_bin, token_mask=mask)).sum())(scores)
    assert np.isfinite(grad).all() and np.abs(grad[:, :, ~mask[0]]).max() == 0.0


def test_masked_gem_is_the_gem_of_the_selected_tokens():
    x = np.random.default_rng(1).uniform(size=(2, 6, 5)).astype(np.float32)
    mask = np.array([[1, 1, 0, 1, 0, 0], [1, 1, 1, 1, 1, 1]], bool)
    ours = gem(x, 3.0, axis=1, mask=mask[:, :, None])
    np.testing.assert_allclose(ours[0], gem(x[0, mask[0]], 3.0, axis=0), atol=1e-7)
    np.testing.assert_allclose(ours[1], gem(x[1], 3.0, axis=0), atol=1e-7)


def test_unipr3d_do_opt(heads_golden):
    g = {k.removeprefix("do_opt."): v for k, v in heads_golden.items() if k.startswith("do_opt.")}
    # The reference takes features (B, l, n) and scores (B, m, n); ours are token-major.
    assignment = cluster_assignment(g["scores"].transpose(0, 2, 1), g["dust_bin"])
    ours = aggregate_clusters(g["features"].transpose(0, 2, 1), assignment)
    np.testing.assert_allclose(ours, g["output"], atol=BOUND, rtol=0)


def test_l2_normalize_has_a_finite_gradient_at_zero():
    from unipr3d_jax.optimal_transport import l2_normalize

    x = jnp.zeros((2, 4)).at[1].set(jnp.array([3.0, 4.0, 0.0, 0.0]))
    grad = jax.grad(lambda v: jnp.sum(l2_normalize(v) * jnp.arange(4.0)))(x)
    assert np.isfinite(np.asarray(grad)).all()
    np.testing.assert_allclose(l2_normalize(x)[1], [0.6, 0.8, 0.0, 0.0], rtol=1e-6)
