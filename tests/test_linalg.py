"""The batched solves of drake_svgd.stein.linalg against dense references."""
import numpy as np
import pytest

from drake_svgd.stein.linalg import PIVOT, damped_step, damped_system, weighted_gram

TINY = np.finfo(float).tiny


def _block_jacobian(n, m, d, width, rng):
    """A trajectory-like Jacobian: row r touches ``width`` consecutive variables, the
    window sliding along the variables (collocation rows of successive knots)."""
    J = np.zeros((n, m, d))
    for r in range(m):
        c0 = min((r * (d - width)) // max(m - 1, 1), d - width)
        J[:, r, c0:c0 + width] = rng.normal(size=(n, width))
    return J


def _svd_step(J, r, lam, radius=None):
    """-V diag(s / (s^2 + lambda)) U^T r, scaled back to ``radius`` by bisection on lambda
    (the definition, with no Newton iteration)."""
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    c = np.einsum("nmk,nm->nk", U, r)
    out = []
    for i in range(J.shape[0]):
        def step(x, i=i):
            return -Vt[i].T @ (c[i] * s[i] / (s[i] ** 2 + x))
        x = lam[i]
        if radius is not None and np.linalg.norm(step(x)) > radius[i]:
            lo, hi = x, x + 1.0
            while np.linalg.norm(step(hi)) > radius[i]:
                hi *= 2.0
            for _ in range(200):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if np.linalg.norm(step(mid)) > radius[i] else (lo, mid)
            x = hi
        out.append(step(x))
    return np.array(out)


@pytest.mark.parametrize("m, d", [(40, 60), (60, 40), (3, 7)])
def test_gram_step_is_the_svd_step_to_rounding(m, d):
    # The step solved with the Gram matrix of the smaller space equals the SVD formula at
    # the same lambda (mu times the Gram matrix's trace) to rounding: unbounded, and with a
    # step bound that binds (the secular equation's root).
    rng = np.random.default_rng(m * d)
    n = 5
    J = _block_jacobian(n, m, d, min(9, d), rng)
    r = rng.normal(size=(n, m))
    system = damped_system(J, r)
    assert not system.deficient.any()
    mu = np.full(n, 1e-6)
    lam = mu * np.trace(system.gram, axis1=1, axis2=2) + TINY
    np.testing.assert_allclose(damped_step(system, mu, np.full(n, np.inf)),
                               _svd_step(J, r, lam), rtol=1e-9, atol=1e-12)
    free = np.linalg.norm(_svd_step(J, r, lam), axis=1)
    radius = free * rng.uniform(0.05, 0.9, n)
    bounded = damped_step(system, mu, radius)
    np.testing.assert_allclose(np.linalg.norm(bounded, axis=1), radius, rtol=1e-9)
    np.testing.assert_allclose(bounded, _svd_step(J, r, lam, radius), rtol=1e-7, atol=1e-10)


def test_a_rank_deficient_jacobian_is_solved_by_its_svd():
    # Two equal columns: J^T J is singular, its Cholesky pivot falls to rounding, and the
    # particle is solved by the SVD of J at lambda = mu s_max^2 (near the minimum-norm
    # step: nearly equal moves in the two columns), not by a Gram matrix that would lose
    # about 1 / PIVOT of its accuracy. A well-conditioned particle in the same batch keeps
    # the Gram path.
    rng = np.random.default_rng(1)
    J = rng.normal(size=(2, 12, 3))
    J[0, :, 1] = J[0, :, 0]
    r = rng.normal(size=(2, 12))
    system = damped_system(J, r)
    assert system.deficient.tolist() == [True, False]
    mu = 1e-12
    step = damped_step(system, np.full(2, mu), np.full(2, np.inf))
    s_max = np.linalg.svd(J[:1], compute_uv=False)[:, 0]
    np.testing.assert_allclose(step[:1], _svd_step(J[:1], r[:1], mu * s_max ** 2 + TINY),
                               rtol=1e-12)
    np.testing.assert_allclose(step[0], -np.linalg.pinv(J[0]) @ r[0], rtol=1e-3)
    np.testing.assert_allclose(step[1], -np.linalg.lstsq(J[1], r[1], rcond=None)[0],
                               rtol=1e-8)
    assert PIVOT < 1e-6


def test_zero_rows_and_columns_add_nothing_to_the_step():
    # An inactive inequality is a zero row with a zero residual; a row with no Jacobian and
    # a nonzero residual (a particle where the constraint is flat) cannot be reduced to
    # first order. Neither makes the system rank-deficient nor changes the step: it is the
    # step of the other rows alone.
    rng = np.random.default_rng(2)
    J = rng.normal(size=(3, 5, 8))
    r = rng.normal(size=(3, 5))
    J[:, 1] = 0.0
    r[0, 1] = 0.0
    r[1, 1] = 3.0
    system = damped_system(J, r)
    assert not system.deficient.any()
    keep = [0, 2, 3, 4]
    alone = damped_system(J[:, keep], r[:, keep])
    mu = np.full(3, 1e-12)
    np.testing.assert_allclose(damped_step(system, mu, np.full(3, np.inf)),
                               damped_step(alone, mu, np.full(3, np.inf)), rtol=1e-9)


def test_weighted_gram_over_the_nonzeros_is_the_dense_product():
    # J^T diag(w) J from the products of the nonzeros only equals the dense batched product
    # to rounding, on a trajectory-like pattern (sparse path) and on a dense Jacobian.
    rng = np.random.default_rng(3)
    for J in (_block_jacobian(4, 50, 80, 7, rng), rng.normal(size=(4, 6, 5))):
        w = rng.uniform(0.0, 5.0, size=J.shape[:2])
        dense = np.swapaxes(J * w[:, :, None], 1, 2) @ J
        np.testing.assert_allclose(weighted_gram(J, w), dense, rtol=1e-12,
                                   atol=1e-12 * np.abs(dense).max())
    assert weighted_gram(np.zeros((2, 0, 3)), np.zeros((2, 0))).shape == (2, 3, 3)
