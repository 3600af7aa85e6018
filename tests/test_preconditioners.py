"""The Gauss-Newton metric of drake_svgd.stein.preconditioners: dense, by blocks, memoised."""
import numpy as np
import pytest

from drake_svgd.stein import preconditioners
from drake_svgd.stein.base import Geometry
from drake_svgd.stein.formulations import AugmentedLagrangian
from drake_svgd.stein.kernels import RBFKernel
from drake_svgd.stein.preconditioners import (
    CurvatureContext,
    GaussNewton,
    SecantCurvature,
    gauss_newton_direction,
)
from drake_svgd.stein.problem import Evaluation


def _case(n, d, m, constant, rng):
    """Particles, a direction, and an evaluation with m equality rows and m inequality rows
    (half of them violated): constant Jacobians broadcast over the particles (linear rows)
    or a Jacobian per particle."""
    X = rng.normal(size=(n, d))
    if constant:
        Jh = np.broadcast_to(rng.normal(size=(m, d)), (n, m, d))
        Jg = np.broadcast_to(rng.normal(size=(m, d)), (n, m, d))
    else:
        Jh, Jg = rng.normal(size=(n, m, d)), rng.normal(size=(n, m, d))
    E = Evaluation(cost=np.zeros(n), equalities=rng.normal(size=(n, m)),
                   inequalities=rng.normal(size=(n, m)), cost_gradient=np.zeros((n, d)),
                   equality_jacobian=Jh, inequality_jacobian=Jg)
    geometry = Geometry(np.zeros((n, d)), np.zeros((n, d)), np.zeros((n, d)),
                        np.ones((n, d)), Jh, Jg, RBFKernel()(X))
    formulation = AugmentedLagrangian(initial_penalty=5.0)
    params = formulation.init(1, m, m)
    return X, rng.normal(size=(n, d)), geometry, formulation, params, E


@pytest.mark.parametrize("constant, secant, smooth", [
    (True, False, True), (False, False, True), (False, True, True), (True, False, False)])
def test_the_metric_by_blocks_solves_the_dense_metric(monkeypatch, constant, secant, smooth):
    # Above _DENSE_BYTES the metric is formed a block of particles at a time (with linear
    # rows and a constant Hessian, from two kernel-averaged vectors instead of n matrices):
    # the same arithmetic reassociated, so the direction equals the dense one to rounding,
    # also with coordinates held on a bound.
    rng = np.random.default_rng(int(constant) + 2 * int(secant) + 4 * int(smooth))
    n, d, m = 30, 6, 4
    X, phi, geometry, formulation, params, E = _case(n, d, m, constant, rng)
    C = np.diag(rng.uniform(1.0, 3.0, d))
    if secant:
        part = GaussNewton(SecantCurvature())
        B = rng.normal(size=(n, d, d))
        state = np.einsum("nij,nkj->nik", B, B) + np.eye(d)
        state[::3] = 0.0           # particles without a curvature pair yet
    else:
        part, state = GaussNewton(C), None
    active = rng.uniform(size=(n, d)) < 0.1
    context = CurvatureContext(2.0, formulation, params, E, smooth, state, active)
    part.check(d)
    dense = part(phi, geometry, context)
    monkeypatch.setattr(preconditioners, "_DENSE_BYTES", 8 * d * d * 7)   # blocks of 7
    blocks = GaussNewton(part.secant if secant else C)
    blocks.check(d)
    got = blocks(phi, geometry, context)
    np.testing.assert_allclose(got, dense, rtol=1e-9, atol=1e-12 * np.abs(dense).max())
    assert np.all(got[active] == 0.0)


def test_a_steps_second_solve_reuses_the_metric_and_gives_the_direct_solve():
    # The driver solves twice at one point (the second time without the coordinates the
    # first trial pushes through a bound): the memoised metric gives what a direct solve
    # with the same inputs gives, and a new point is never served the old matrix.
    rng = np.random.default_rng(7)
    n, d, m = 8, 5, 3
    X, phi, geometry, formulation, params, E = _case(n, d, m, False, rng)
    C = np.eye(d)
    part = GaussNewton(C)
    part.check(d)
    context = CurvatureContext(1.0, formulation, params, E, True, None, None)
    first = part(phi, geometry, context)
    active = np.zeros((n, d), dtype=bool)
    active[:, 0] = True
    second = part(phi, geometry, context._replace(active=active))
    A_cost = np.broadcast_to(C, (n, d, d))
    for got, held in ((first, None), (second, active)):
        expected = gauss_newton_direction(phi, A_cost, E.equality_jacobian,
                                          E.inequality_jacobian, formulation, params, E,
                                          geometry.kernel, False, held)
        np.testing.assert_allclose(got, expected, rtol=1e-12)
    _, _, moved, _, _, E2 = _case(n, d, m, False, np.random.default_rng(8))
    geometry2 = geometry._replace(equality_jacobian=E2.equality_jacobian,
                                  inequality_jacobian=E2.inequality_jacobian)
    third = part(phi, geometry2, context._replace(evaluation=E2))
    expected = gauss_newton_direction(phi, A_cost, E2.equality_jacobian,
                                      E2.inequality_jacobian, formulation, params, E2,
                                      geometry.kernel, False)
    np.testing.assert_allclose(third, expected, rtol=1e-12)
    assert not np.allclose(third, first)
    import pickle
    assert pickle.loads(pickle.dumps(part))._memo is None
