"""Tests for drake_svgd.stein.restoration.restore_feasibility."""
import numpy as np
import pytest

from drake_svgd.stein.problem import CallbackProblem
from drake_svgd.stein.restoration import restore_feasibility


def _zero_cost(X):
    return np.zeros(X.shape[0]), np.zeros_like(X)


def _unit_disk(X):
    # g(x) = |x|^2 - 1 <= 0, Jacobian 2 x.
    return (np.sum(X * X, axis=1) - 1.0)[:, None], 2.0 * X[:, None, :]


def _line(X):
    # h(x) = x0 + x1 - 1 = 0, Jacobian (1, 1).
    return (X[:, 0] + X[:, 1] - 1.0)[:, None], np.ones((X.shape[0], 1, 2))


def test_outside_particles_land_on_the_circle_by_the_minimum_norm_move():
    # J = 2x is radial, so the min-norm Gauss-Newton step dx = -2x (|x|^2 - 1) / (4 |x|^2)
    # stays on the ray through x: the particle converges to x / |x|, the nearest point of
    # the disk, and moves by |x| - 1.
    problem = CallbackProblem(2, _zero_cost, inequalities=_unit_disk)
    X = np.array([[2.0, 0.0], [3.0, 4.0], [0.1, -0.2], [0.0, 0.0], [-0.3, 0.9]])
    X_before = X.copy()
    X_new, info = restore_feasibility(problem, X, tolerance=1e-12)
    assert np.array_equal(X, X_before)  # input untouched
    np.testing.assert_allclose(X_new[:2], [[1.0, 0.0], [0.6, 0.8]], atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(X_new[:2] - X[:2], axis=1), [1.0, 4.0],
                               atol=1e-10)
    assert np.all(np.sum(X_new[:2] ** 2, axis=1) - 1.0 <= 1e-12)
    # Feasible particles are unchanged bit for bit.
    assert np.array_equal(X_new[2:], X[2:])
    assert info.num_infeasible == 0 and info.max_violation <= 1e-12


def test_equality_line_is_met_and_the_move_is_the_orthogonal_projection():
    # Linear h: one Gauss-Newton step is the projection x - h(x)/2 (1, 1), up to the damping
    # lambda = 1e-12, which leaves h lambda / (2 + lambda) ~ 1e-12 |h| < 1e-10: one iteration.
    problem = CallbackProblem(2, _zero_cost, equalities=_line)
    X = np.array([[0.0, 0.0], [3.0, -1.0], [-2.0, 5.0], [0.25, 0.75]])
    X_new, info = restore_feasibility(problem, X, tolerance=1e-10)
    h = X_new[:, 0] + X_new[:, 1] - 1.0
    assert np.all(np.abs(h) <= 1e-10)
    hx = X[:, 0] + X[:, 1] - 1.0
    np.testing.assert_allclose(X_new, X - 0.5 * hx[:, None] * np.ones(2), atol=1e-10)
    assert np.array_equal(X_new[3], X[3])  # on the line already
    assert info.iterations == 1 and info.num_infeasible == 0


def test_positive_margin_lands_strictly_inside():
    # Aim at g <= -margin: |x|^2 <= 1 - 0.2 for every particle, including the one that was
    # feasible but within the margin (|x|^2 = 0.81 > 0.8); a deep one is left alone.
    problem = CallbackProblem(2, _zero_cost, inequalities=_unit_disk)
    X = np.array([[2.0, 0.0], [0.0, 0.9], [0.1, 0.1]])
    X_new, info = restore_feasibility(problem, X, tolerance=1e-9, margin=0.2)
    r2 = np.sum(X_new ** 2, axis=1)
    assert np.all(r2 < 1.0)
    assert np.all(r2 <= 0.8 + 1e-9)
    np.testing.assert_allclose(r2[:2], 0.8, atol=1e-9)
    assert np.array_equal(X_new[2], X[2])
    assert info.num_infeasible == 0


def test_particle_on_a_box_bound_with_an_outward_step():
    # Box x0 >= 0; constraint g = 1 + x0 - x1 <= 0 (x1 >= 1 + x0). At (0, 0): g = 1,
    # J = (1, -1); the free min-norm step (-1/2, 1/2) pushes x0 through its bound. Freezing
    # x0 and re-solving with J = (0, -1) gives (0, 1): g = 0 in one iteration. (Clipping the
    # free step instead would give (0, 1/2), g = 1/2, and halve the violation per iteration.)
    def g(X):
        return (1.0 + X[:, 0] - X[:, 1])[:, None], np.tile([[[1.0, -1.0]]], (X.shape[0], 1, 1))

    problem = CallbackProblem(2, _zero_cost, inequalities=g, lower=[0.0, -np.inf])
    X_new, info = restore_feasibility(problem, np.array([[0.0, 0.0]]), tolerance=1e-10)
    assert X_new[0, 0] == 0.0
    np.testing.assert_allclose(X_new[0], [0.0, 1.0], atol=1e-10)
    assert info.iterations == 1 and info.num_infeasible == 0


def test_particles_outside_the_box_are_clipped_first():
    problem = CallbackProblem(2, _zero_cost, inequalities=_unit_disk, lower=-0.5, upper=0.5)
    X_new, info = restore_feasibility(problem, np.array([[3.0, -4.0]]), tolerance=1e-10)
    np.testing.assert_array_equal(X_new, [[0.5, -0.5]])
    assert info.num_infeasible == 0 and info.iterations == 0


def test_unreachable_set_is_reported_not_raised():
    # x0^2 + 1 <= 0 has no solution: the particle stays infeasible and the info says so.
    def g(X):
        return (X[:, 0] ** 2 + 1.0)[:, None], np.stack([2 * X[:, 0], 0 * X[:, 1]],
                                                        axis=1)[:, None, :]

    problem = CallbackProblem(2, _zero_cost, inequalities=g)
    X_new, info = restore_feasibility(problem, np.array([[1.0, 2.0]]), tolerance=1e-8,
                                      max_iterations=30)
    assert info.num_infeasible == 1
    assert info.max_violation == pytest.approx(1.0, abs=1e-3)
    assert np.all(np.isfinite(X_new))
