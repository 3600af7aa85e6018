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



def test_a_particle_creeping_to_a_nonzero_merit_minimum_stops_on_the_stall_rule():
    # h = (x + 1, 0.9 x^2 + x - 1) = 0 has no solution; the merit's minimum is at x = 0
    # (merit 2), a large-residual least-squares problem where Gauss-Newton converges only
    # linearly (rate ~0.9, Dennis & Schnabel's example), so from x = 2 the merit halves once
    # and then creeps. The stall rule stops the particle 10 iterations after the last
    # halving; without it the creep runs until the decrease is lost in rounding (131
    # iterations here). Both report the particle infeasible.
    def h(X):
        x = X[:, 0]
        J = np.stack([np.ones_like(x), 1.8 * x + 1.0], axis=1)[:, :, None]
        return np.stack([x + 1.0, 0.9 * x ** 2 + x - 1.0], axis=1), J

    problem = CallbackProblem(1, _zero_cost, equalities=h)
    X = np.array([[2.0]])
    _, info = restore_feasibility(problem, X, tolerance=1e-9, max_iterations=500)
    assert info.num_infeasible == 1 and 10 <= info.iterations <= 20
    _, creep = restore_feasibility(problem, X, tolerance=1e-9, max_iterations=500,
                                   stall_iterations=None)
    assert creep.num_infeasible == 1 and creep.iterations >= 100

# ---- damped least squares: any shape and rank of J, non-finite particles, reporting --------
def test_more_rows_than_variables_consistent_system_lands_on_the_unique_point():
    # Five consistent linear rows on two variables, all zero at x* = (1, 2):
    # h_k = a_k . (x - x*), a_k = (1, 0), (0, 1), (1, 1), (1, -1), (2, 3). J has full column
    # rank 2, so the damped Gauss-Newton step (mu = 1e-12) solves J dx = -r exactly up to
    # ~1e-12 relative: every particle reaches x* in one iteration.
    A = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, -1.0], [2.0, 3.0]])
    x_star = np.array([1.0, 2.0])

    def h(X):
        return (X - x_star) @ A.T, np.broadcast_to(A, (X.shape[0], 5, 2)).copy()

    problem = CallbackProblem(2, _zero_cost, equalities=h)
    X = np.array([[0.0, 0.0], [10.0, -3.0], [1.0, 2.0]])
    X_new, info = restore_feasibility(problem, X, tolerance=1e-9)
    np.testing.assert_allclose(X_new, np.tile(x_star, (3, 1)), atol=1e-9)
    assert info.iterations == 1 and info.num_infeasible == 0
    assert np.array_equal(X_new[2], X[2])


def test_duplicated_large_equality_rows_more_rows_than_variables():
    # h = 1e3 (x0 + x1 - 1) three times: m = 3 > d = 2 and J = 1e3 [[1, 1]] * 3 has rank 1.
    # J^T J + 1e-12 I is singular in floating point (the 1e-12 is lost against 6e6), which a
    # normal-equation solve cannot take. The minimum-norm correction is still the orthogonal
    # projection onto the line x0 + x1 = 1: x - (x0 + x1 - 1) / 2 (1, 1).
    def h(X):
        row = 1e3 * (X[:, 0] + X[:, 1] - 1.0)
        return np.stack([row] * 3, axis=1), np.full((X.shape[0], 3, 2), 1e3)

    problem = CallbackProblem(2, _zero_cost, equalities=h)
    X = np.array([[0.0, 0.0], [3.0, -1.0], [-2.0, 5.0]])
    X_new, info = restore_feasibility(problem, X, tolerance=1e-8)
    hx = X[:, 0] + X[:, 1] - 1.0
    np.testing.assert_allclose(X_new, X - 0.5 * hx[:, None], atol=1e-10)
    assert info.num_infeasible == 0


def test_rank_deficient_rows_project_onto_the_affine_set():
    # Twelve rows on three variables spanning only {(1, 1, 0), (0, 0, 1)}: rows
    # c_k (x0 + x1 - 1) and e_k (x2 - 2) (and sums of both). The solution set is the line
    # {x0 + x1 = 1, x2 = 2}; the minimum-norm move from x is its orthogonal projection:
    # x0, x1 each shift by -(x0 + x1 - 1) / 2 and x2 becomes 2.
    c = np.linspace(0.5, 3.0, 12)
    e = np.cos(np.arange(12.0))

    def h(X):
        u, w = X[:, 0] + X[:, 1] - 1.0, X[:, 2] - 2.0
        J = np.stack([np.tile(c, (X.shape[0], 1)), np.tile(c, (X.shape[0], 1)),
                      np.tile(e, (X.shape[0], 1))], axis=2)
        return u[:, None] * c + w[:, None] * e, J

    problem = CallbackProblem(3, _zero_cost, equalities=h)
    X = np.array([[0.0, 0.0, 0.0], [4.0, -1.0, 7.0]])
    X_new, info = restore_feasibility(problem, X, tolerance=1e-9)
    u = X[:, 0] + X[:, 1] - 1.0
    expected = np.column_stack([X[:, 0] - u / 2, X[:, 1] - u / 2, np.full(2, 2.0)])
    np.testing.assert_allclose(X_new, expected, atol=1e-8)
    assert info.num_infeasible == 0


def _circle_equality(X):
    # h = x0^2 + x1^2 - 1, gradient 2 x: zero at the origin.
    return (np.sum(X * X, axis=1) - 1.0)[:, None], 2.0 * X[:, None, :]


def test_zero_jacobian_at_the_start_is_reported_not_raised():
    # At the origin h = -1 and grad h = 0: no step can reduce |h| to first order, so the
    # particle stays where it is and is reported infeasible; the particle at (2, 0) in the
    # same batch still reaches the circle at (1, 0) (J radial, see the disk test above).
    problem = CallbackProblem(2, _zero_cost, equalities=_circle_equality)
    X = np.array([[0.0, 0.0], [2.0, 0.0]])
    X_new, info = restore_feasibility(problem, X, tolerance=1e-10)
    assert np.array_equal(X_new[0], X[0])
    np.testing.assert_allclose(X_new[1], [1.0, 0.0], atol=1e-10)
    assert info.feasible.tolist() == [False, True]
    assert info.num_infeasible == 1 and info.max_violation == pytest.approx(1.0)
    np.testing.assert_allclose(info.displacement, [0.0, 1.0], atol=1e-10)


def _nan_above(threshold, calls):
    # h = x0 - 1 (d = 1), but NaN (value and Jacobian) where x0 > threshold.
    def h(X):
        calls.append(X.copy())
        bad = X[:, 0] > threshold
        value = np.where(bad, np.nan, X[:, 0] - 1.0)[:, None]
        jac = np.where(bad[:, None, None], np.nan, np.ones((X.shape[0], 1, 1)))
        return value, jac
    return h


def test_nan_at_the_start_leaves_the_particle_and_reports_it():
    # Particle 1 starts in the NaN region (x0 = 7 > 5): left bitwise where it is, reported
    # not feasible with an infinite violation; particle 0 is restored to x0 = 1 (linear h,
    # one Gauss-Newton step) and particle 2 is feasible already.
    problem = CallbackProblem(1, _zero_cost, equalities=_nan_above(5.0, []))
    X = np.array([[0.0], [7.0], [1.0]])
    X_new, info = restore_feasibility(problem, X, tolerance=1e-10)
    np.testing.assert_allclose(X_new[0], [1.0], atol=1e-10)
    assert np.array_equal(X_new[1:], X[1:])
    assert info.feasible.tolist() == [True, False, True]
    assert info.num_non_finite == 1 and info.num_infeasible == 1
    assert info.max_violation == np.inf
    np.testing.assert_allclose(info.displacement, [1.0, 0.0, 0.0], atol=1e-10)


def test_nan_at_a_trial_point_is_a_rejected_trial():
    # h = exp(x0) - 1 is NaN for x0 > 2. From x0 = -3 the Gauss-Newton step is
    # (1 - e^-3) / e^-3 = e^3 - 1 ~ 19, landing at ~16 in the NaN region: that trial must be
    # rejected and the damping raised; damped steps then converge to the root x0 = 0.
    calls = []

    def h(X):
        calls.append(X.copy())
        bad = X[:, 0] > 2.0
        e = np.exp(np.minimum(X[:, 0], 2.0))
        return (np.where(bad, np.nan, e - 1.0)[:, None],
                np.where(bad, np.nan, e)[:, None, None])

    problem = CallbackProblem(1, _zero_cost, equalities=h)
    X_new, info = restore_feasibility(problem, np.array([[-3.0]]), tolerance=1e-10)
    assert any(np.any(Z[:, 0] > 2.0) for Z in calls)   # the NaN trial really happened
    assert abs(X_new[0, 0]) <= 1e-9
    assert info.num_infeasible == 0 and info.num_non_finite == 0


class _RaisingProblem:
    """A problem whose evaluate raises FloatingPointError on non-finite output, as the Drake
    adapter does, instead of returning NaN."""

    def __init__(self, inner):
        self.inner = inner
        self.num_vars, self.lower, self.upper = inner.num_vars, inner.lower, inner.upper
        self.num_equalities = inner.num_equalities
        self.num_inequalities = inner.num_inequalities

    def evaluate(self, X, gradients=True):
        E = self.inner.evaluate(X, gradients)
        if not np.isfinite(E.equalities).all():
            raise FloatingPointError("non-finite value")
        return E


def test_an_evaluator_that_raises_on_nan_is_bisected_to_the_particle():
    # Same as the NaN-at-start case, through an evaluate that raises for the whole batch:
    # the particle at x0 = 7 is found by bisection and left; the others are restored.
    problem = _RaisingProblem(CallbackProblem(1, _zero_cost, equalities=_nan_above(5.0, [])))
    X = np.array([[0.0], [7.0], [-2.0], [1.0]])
    X_new, info = restore_feasibility(problem, X, tolerance=1e-10)
    np.testing.assert_allclose(X_new[[0, 2, 3]], [[1.0]] * 3, atol=1e-10)
    assert np.array_equal(X_new[1], X[1])
    assert info.feasible.tolist() == [True, False, True, True]
    assert info.num_non_finite == 1


def test_feasible_particles_are_returned_bit_for_bit_and_displacement_is_the_move():
    # Inside the disk, on its boundary, and outside the box by less than the tolerance: all
    # feasible as given, so their rows are the input's bits (not re-clipped or re-solved).
    # The infeasible ones move, and the reported displacement is |X_new - X| row by row.
    problem = CallbackProblem(2, _zero_cost, inequalities=_unit_disk, lower=-0.9, upper=0.9)
    rng = np.random.default_rng(0)
    inside = rng.uniform(-0.5, 0.5, size=(5, 2))
    on_boundary = np.array([[0.6, 0.8]])   # |x|^2 = 1 to rounding
    just_out = np.array([[0.9 + 1e-11, 0.0]])
    outside = np.array([[0.85, 0.85], [0.0, 3.0]])
    X = np.vstack([inside, np.array([[0.6, 0.8 - 1e-13]]), just_out, outside, on_boundary])
    X_new, info = restore_feasibility(problem, X, tolerance=1e-9)
    fixed = [0, 1, 2, 3, 4, 5, 6, 9]
    assert X_new[fixed].tobytes() == X[fixed].tobytes()
    assert np.all(np.sum(X_new[7:9] ** 2, axis=1) <= 1.0 + 1e-9)
    assert np.all((X_new[7:9] >= -0.9) & (X_new[7:9] <= 0.9))
    np.testing.assert_allclose(info.displacement, np.linalg.norm(X_new - X, axis=1),
                               rtol=1e-15, atol=0)
    assert np.all(info.displacement[fixed] == 0.0) and np.all(info.displacement[7:9] > 0)
    assert info.feasible.all()


def test_inequalities_with_a_box_follow_the_active_set():
    # Box [0, 1]^2; g1 = 1.5 - x0 - x1 <= 0, g2 = x0 - x1 - 0.8 <= 0.
    # (0, 0): g1 = 1.5 active, g2 = -0.8 not; min-norm step along (1, 1): (0.75, 0.75).
    # (1, 0): both active, r = (0.5, 0.2), J = [[-1, -1], [1, -1]] (orthogonal rows): the
    #   free step is -J^T r / 2 = (0.15, 0.35); x0 = 1 is at its upper bound and would be
    #   pushed out, so x0 is frozen and x1 solves both rows in least squares: x1 = 0.35. Then
    #   g1 = 0.15 > 0 and g2 = -0.15 (inactive): x0 frozen again, x1 = 0.5. End (1, 0.5).
    # (0.9, 0.9) is feasible and unchanged.
    def g(X):
        n = X.shape[0]
        values = np.column_stack([1.5 - X[:, 0] - X[:, 1], X[:, 0] - X[:, 1] - 0.8])
        return values, np.tile([[[-1.0, -1.0], [1.0, -1.0]]], (n, 1, 1))

    problem = CallbackProblem(2, _zero_cost, inequalities=g, lower=0.0, upper=1.0)
    X = np.array([[0.0, 0.0], [1.0, 0.0], [0.9, 0.9]])
    X_new, info = restore_feasibility(problem, X, tolerance=1e-10)
    np.testing.assert_allclose(X_new, [[0.75, 0.75], [1.0, 0.5], [0.9, 0.9]], atol=1e-10)
    assert X_new[1, 0] == 1.0 and np.array_equal(X_new[2], X[2])
    assert info.iterations == 2 and info.num_infeasible == 0
