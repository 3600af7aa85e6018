"""Tests for drake_svgd.problems.trajectory against real pydrake (no mocks)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import SnoptSolver

from drake_svgd import evaluators
from drake_svgd.problems.trajectory import (
    TrajectoryProblem,
    default_obstacles,
    make_trajectory_problem,
    segment_circle_clearance,
    segment_circle_clearance_batch,
)


def _raw_t(tp: TrajectoryProblem, X: np.ndarray) -> np.ndarray:
    """Unclamped closest-point parameters (n, m), rows in the module's segment-major order."""
    P = tp.path(X)
    A, D = P[:, :-1, None, :], (P[:, 1:] - P[:, :-1])[:, :, None, :]
    w = tp.centres[None, None] - A
    return (np.sum(w * D, -1) / np.sum(D * D, -1)).reshape(len(X), -1)


def _drake_autodiff(binding, z):
    ad = binding.evaluator().Eval(InitializeAutoDiff(z))
    return ExtractValue(ad).reshape(-1), ExtractGradient(ad)


def _corner_particles(tp: TrajectoryProblem) -> np.ndarray:
    """Paths with a sharp corner right next to a circle, so both adjacent segments' closest
    point to that centre is the corner waypoint (t clamped to 1 then 0)."""
    T = tp.num_waypoints
    rows = []
    for j in range(3):
        c, r = tp.centres[j], tp.radii[j]
        x = tp.straight_line().reshape(T, 2).copy()
        k = 2 + 3 * j
        # Waypoint k just outside the circle, its neighbours pulled far away on the far side,
        # so the path has a spike whose tip is the closest point to c.
        x[k] = c + (r + 0.3) * np.array([0.0, -1.0])
        x[k - 1] = x[k] + np.array([-1.0, -2.0])
        x[k + 1] = x[k] + np.array([1.0, -2.0])
        rows.append(x.reshape(-1))
    return np.array(rows)


@pytest.fixture(scope="module")
def tp() -> TrajectoryProblem:
    return make_trajectory_problem()


@pytest.fixture(scope="module")
def tp_plain() -> TrajectoryProblem:
    return make_trajectory_problem(vectorized=False)


# ------------------------------------------------------------------------------------------
# Constraint: batch vs Drake AutoDiff of the per-point function
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["vectorized", "plain"])
def test_batch_matches_drake_autodiff_including_clamped(tp, tp_plain, which):
    prob = tp if which == "vectorized" else tp_plain
    rng = np.random.default_rng(0)
    X = np.vstack([prob.initial_particles(6, rng), _corner_particles(prob)])
    vals, jac = prob.clearance_batch(X)
    m, k = prob.num_clearance_rows, prob.num_vars
    assert vals.shape == (len(X), m) and jac.shape == (len(X), m, k)

    t = _raw_t(prob, X)
    lo, hi, mid = t <= 0.0, t >= 1.0, (t > 0.0) & (t < 1.0)
    assert lo.any() and hi.any() and mid.any()
    # The corner particles deliberately put the closest point at the corner waypoint.
    for i, j in enumerate(range(3)):
        kk = 2 + 3 * j  # corner waypoint index, path point kk + 1
        row_in = kk * prob.num_obstacles + j  # segment kk ends at the corner
        row_out = (kk + 1) * prob.num_obstacles + j  # segment kk + 1 starts there
        assert t[6 + i, row_in] >= 1.0 and t[6 + i, row_out] <= 0.0
        # ... and the clamped gradient is the endpoint-distance gradient.
        e = X[6 + i].reshape(-1, 2)[kk] - prob.centres[j]
        u = e / np.linalg.norm(e)
        np.testing.assert_allclose(jac[6 + i, row_in, 2 * kk : 2 * kk + 2], u, atol=1e-12)
        np.testing.assert_allclose(jac[6 + i, row_out, 2 * kk : 2 * kk + 2], u, atol=1e-12)

    binding = prob.clearance_binding
    for i, z in enumerate(X):
        v_ad, J_ad = _drake_autodiff(binding, z)
        np.testing.assert_allclose(v_ad, vals[i], rtol=0, atol=1e-10)
        np.testing.assert_allclose(J_ad, jac[i], rtol=0, atol=1e-10)
        # EvalBinding takes the program's decision variables, which are exactly z.
        np.testing.assert_allclose(prob.prog.EvalBinding(binding, z), vals[i], rtol=0, atol=1e-10)
        # Each row touches at most 4 variables.
        assert np.max(np.count_nonzero(jac[i], axis=1)) <= 4


def test_distance_is_exact_against_dense_sampling(tp):
    """Independent of the gradient code: distance = min over a fine grid on each segment."""
    X = np.vstack([tp.initial_particles(3, 5), _corner_particles(tp)[:1]])
    vals = segment_circle_clearance_batch(
        X, tp.start, tp.goal, tp.centres, tp.radii, gradients=False
    )
    P = tp.path(X)
    s = np.linspace(0.0, 1.0, 20001)
    for i in range(len(X)):
        for seg in range(tp.num_waypoints + 1):
            pts = P[i, seg][None, :] + s[:, None] * (P[i, seg + 1] - P[i, seg])[None, :]
            for j in range(tp.num_obstacles):
                brute = np.min(np.linalg.norm(pts - tp.centres[j], axis=1)) - tp.radii[j]
                got = vals[i, seg * tp.num_obstacles + j]
                assert got <= brute + 1e-12
                assert got >= brute - 1e-6  # grid resolution


def test_degenerate_zero_length_segment_matches_autodiff(tp_plain):
    z = tp_plain.straight_line()
    z[2:4] = z[0:2]  # waypoints 0 and 1 coincide
    vals, jac = tp_plain.clearance_batch(z[None])
    v_ad, J_ad = _drake_autodiff(tp_plain.clearance_binding, z)
    assert np.all(np.isfinite(jac))
    np.testing.assert_allclose(v_ad, vals[0], atol=1e-10)
    np.testing.assert_allclose(J_ad, jac[0], atol=1e-10)


def test_vectorized_binding_registered_with_adapter(tp, tp_plain):
    ev = tp.clearance_binding.evaluator()
    assert evaluators.get_vectorized_evaluator(ev) is not None
    kern = evaluators.make_kernel(tp.clearance_binding)
    assert kern.kind == "vectorized"
    X = tp.initial_particles(4, 1)
    v, J = kern(X)
    v2, J2 = tp.clearance_batch(X)
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(J, J2)
    # vectorized=False: plain Drake constraint, nothing attached.
    assert evaluators.get_vectorized_evaluator(tp_plain.clearance_binding.evaluator()) is None
    np.testing.assert_array_equal(tp.clearance_binding.evaluator().lower_bound(),
                                  np.full(tp.num_clearance_rows, tp.margin))
    assert np.all(np.isinf(tp.clearance_binding.evaluator().upper_bound()))


def test_per_point_rejects_symbolic(tp):
    with pytest.raises(TypeError, match="z"):
        tp.clearance(tp.decision_variables)


# ------------------------------------------------------------------------------------------
# Cost
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("T,dt", [(20, None), (1, None), (5, 0.5)])
def test_cost_matrices_match_direct_sum_of_squared_accelerations(T, dt):
    prob = make_trajectory_problem(num_waypoints=T, dt=dt, vectorized=False)
    rng = np.random.default_rng(3)
    X = prob.initial_particles(5, rng)
    P = prob.path(X)
    direct = np.zeros(len(X))
    for i in range(len(X)):
        for kk in range(1, T + 1):
            a = P[i, kk - 1] - 2 * P[i, kk] + P[i, kk + 1]
            direct[i] += a @ a
    direct *= 1.0 if dt is None else dt**-4
    np.testing.assert_allclose(prob.acceleration_cost(X), direct, rtol=1e-12)
    ev = prob.cost_binding.evaluator()
    Q, b, c = prob.cost_matrices()
    np.testing.assert_allclose(ev.Q(), Q, atol=1e-12)
    np.testing.assert_allclose(ev.b(), b, atol=1e-12)
    assert ev.c() == pytest.approx(c, rel=1e-14)
    for i, z in enumerate(X):
        assert prob.prog.EvalBinding(prob.cost_binding, z)[0] == pytest.approx(direct[i], rel=1e-10)


def test_acceleration_hessian_is_drake_Q_banded_and_exact():
    prob = make_trajectory_problem(num_waypoints=8, vectorized=False)
    H = prob.acceleration_hessian()
    np.testing.assert_allclose(H, prob.cost_binding.evaluator().Q(), atol=1e-12)
    np.testing.assert_allclose(H, H.T, atol=0)
    assert np.linalg.eigvalsh(H).min() > 0
    i, j = np.indices(H.shape)
    assert np.all(H[np.abs(i - j) > 4] == 0)
    assert np.all(H[(i - j) % 2 == 1] == 0)  # x and y decouple
    assert np.all(H[np.abs(i - j) == 4] != 0)  # the band is really 4 wide
    # Exact second-order identity of a quadratic: f(z+d) = f(z) + g.d + 0.5 d'Hd.
    rng = np.random.default_rng(0)
    z, d = rng.standard_normal(16), rng.standard_normal(16)
    Q, b, _ = prob.cost_matrices()
    f = lambda x: prob.acceleration_cost(x[None])[0]  # noqa: E731
    assert f(z + d) == pytest.approx(f(z) + (Q @ z + b) @ d + 0.5 * d @ H @ d, rel=1e-10)


# ------------------------------------------------------------------------------------------
# Homotopy
# ------------------------------------------------------------------------------------------


def _arc(prob: TrajectoryProblem, height: float) -> np.ndarray:
    z = prob.straight_line().reshape(-1, 2)
    s = np.arange(1, prob.num_waypoints + 1) / (prob.num_waypoints + 1)
    z[:, 1] += height * np.sin(np.pi * s)
    return z.reshape(-1)


def test_homotopy_signature_hand_built_paths():
    prob = make_trajectory_problem(
        num_waypoints=30, obstacles=[[5.0, 0.0, 1.0], [5.0, 3.0, 0.5], [-3.0, 0.0, 0.5]],
        vectorized=False,
    )
    above, below = _arc(prob, 2.0), _arc(prob, -2.0)  # "above" passes between obs 0 and 1
    high = _arc(prob, 5.0)  # above both
    # A path that loops once clockwise around obstacle 0 on its way.
    th = np.linspace(np.pi, -np.pi, 26, endpoint=False)
    loop = np.concatenate([[[1.5, 0.0], [3.0, -0.5]], np.c_[5 + 2 * np.cos(th), 2 * np.sin(th)],
                           [[3.0, 2.0], [8.5, 0.3]]])
    assert loop.shape == (30, 2)
    sig = prob.homotopy_signature(np.vstack([above, below, high, loop.reshape(-1)]))
    # Left-to-right above a centre is clockwise (-1); below is counterclockwise (+1).
    np.testing.assert_array_equal(sig[0], [-1, 1, 0])
    np.testing.assert_array_equal(sig[1], [1, 1, 0])
    np.testing.assert_array_equal(sig[2], [-1, -1, 0])
    assert sig[3, 0] == -3  # one extra clockwise turn around obstacle 0
    # Obstacle 2 sits behind the start on the start-goal line: never "passed" -> 0.
    assert prob.count_homotopy_classes(np.vstack([above, above + 0.01, below, high])) == 3
    # tol: infeasible particles are not counted. ``dent`` passes below centre 0 but through
    # the disc, so it is a distinct class yet infeasible.
    dent = _arc(prob, -0.5)
    assert prob.min_clearance(dent[None])[0] < 0 <= prob.min_clearance(above[None])[0]
    assert prob.count_homotopy_classes(np.vstack([above, dent])) == 2
    assert prob.count_homotopy_classes(np.vstack([above, dent]), tol=1e-6) == 1


def test_signature_is_invariant_under_deformation_within_class(tp):
    X = tp.initial_particles(50, 11)
    sig = tp.homotopy_signature(X)
    assert set(np.unique(sig)) <= {-1, 1, -3, 3, -5, 5}  # all default centres between
    # Small deformations that keep clear of the centres do not change the signature.
    Y = X + 1e-3 * np.random.default_rng(2).standard_normal(X.shape)
    np.testing.assert_array_equal(tp.homotopy_signature(Y), sig)
    assert tp.count_homotopy_classes(X) > 1


# ------------------------------------------------------------------------------------------
# SNOPT end to end
# ------------------------------------------------------------------------------------------


@pytest.mark.skipif(not SnoptSolver().available(), reason="SNOPT not available")
def test_snopt_from_perturbed_starts_gives_feasible_paths(tp):
    solver = SnoptSolver()
    X0 = tp.initial_particles(3, 4)
    sols, costs = [], []
    for x0 in X0:
        res = solver.Solve(tp.prog, x0)
        assert res.is_success(), res.get_solution_result()
        x = res.GetSolution(tp.decision_variables)
        np.testing.assert_array_equal(x, res.GetSolution(tp.prog.decision_variables()))
        assert tp.prog.CheckSatisfied(tp.prog.GetAllConstraints(), x, tol=1e-6)
        mc = tp.min_clearance(x[None])[0]
        drake_min = np.min(tp.prog.EvalBinding(tp.clearance_binding, x)) - tp.margin
        assert mc == pytest.approx(drake_min, abs=1e-12)
        assert -1e-6 <= mc < 1e-4  # active: optimum touches an obstacle
        assert res.get_optimal_cost() == pytest.approx(tp.acceleration_cost(x[None])[0], rel=1e-9)
        sols.append(x)
        costs.append(res.get_optimal_cost())
    # The straight line is infeasible, so the optimum bends.
    assert tp.min_clearance(tp.straight_line()[None])[0] < 0
    assert min(costs) > 0


# ------------------------------------------------------------------------------------------
# Builder, helpers, validation
# ------------------------------------------------------------------------------------------


def test_default_layout_and_structure(tp):
    centres, radii = default_obstacles()
    assert centres.shape == (7, 2) and radii.shape == (7,)
    np.testing.assert_array_equal(tp.centres, centres)
    for p in (tp.start, tp.goal):
        assert np.all(np.linalg.norm(centres - p, axis=1) - radii > tp.margin)
    assert tp.prog.num_vars() == 40
    assert [v.get_id() for v in tp.prog.decision_variables()] == [
        v.get_id() for v in tp.decision_variables
    ]
    assert tp.waypoints.shape == (20, 2)
    assert tp.waypoints[3, 1].get_id() == tp.decision_variables[7].get_id()
    assert len(tp.prog.GetAllConstraints()) == 2  # clearance + workspace box
    assert tp.num_clearance_rows == 21 * 7
    bb = tp.workspace_binding.evaluator()
    np.testing.assert_array_equal(bb.lower_bound(), np.tile(tp.workspace[0], 20))
    with pytest.raises(dataclasses.FrozenInstanceError):
        tp.margin = 0.5
    with pytest.raises(ValueError):
        tp.centres[0, 0] = 1.0


def test_path_and_initial_particles(tp):
    X = tp.initial_particles(7, 0)
    P = tp.path(X)
    assert P.shape == (7, 22, 2)
    np.testing.assert_array_equal(P[:, 0], np.broadcast_to(tp.start, (7, 2)))
    np.testing.assert_array_equal(P[:, -1], np.broadcast_to(tp.goal, (7, 2)))
    np.testing.assert_array_equal(P[:, 1:-1].reshape(7, -1), X)
    np.testing.assert_array_equal(X, tp.initial_particles(7, 0))
    assert np.all(X >= np.tile(tp.workspace[0], 20)) and np.all(X <= np.tile(tp.workspace[1], 20))
    assert np.std(X - tp.straight_line()) > 0.3  # genuinely spread
    # Smooth: second differences much smaller than the offsets themselves.
    acc = P[:, :-2] - 2 * P[:, 1:-1] + P[:, 2:]
    assert np.max(np.abs(acc)) < 0.5 * np.max(np.abs(X - tp.straight_line()))
    S = tp.initial_particles(5, 1, kind="straight")
    assert np.max(np.abs(S - tp.straight_line())) < 1e-2
    assert np.max(np.abs(S - tp.straight_line())) > 0
    with pytest.raises(ValueError, match="kind"):
        tp.initial_particles(3, 0, kind="wiggly")
    with pytest.raises(ValueError, match="n"):
        tp.initial_particles(0, 0)
    with pytest.raises(ValueError, match="X"):
        tp.path(np.zeros((2, 39)))


def test_no_obstacles_allowed():
    prob = make_trajectory_problem(num_waypoints=4, obstacles=np.zeros((0, 3)), vectorized=False)
    assert prob.clearance_binding is None
    X = prob.initial_particles(3, 0)
    assert np.all(np.isinf(prob.min_clearance(X)))
    assert prob.count_homotopy_classes(X) == 1


@pytest.mark.parametrize(
    "kwargs,exc,word",
    [
        (dict(num_waypoints=0), ValueError, "num_waypoints"),
        (dict(num_waypoints=2.5), TypeError, "num_waypoints"),
        (dict(num_waypoints=True), TypeError, "num_waypoints"),
        (dict(start=(2.2, 0.4)), ValueError, "start"),
        (dict(goal=(8.1, 0.85)), ValueError, "goal"),  # inside obstacle 6 + margin
        (dict(start=(0.0, 0.0, 1.0)), ValueError, "start"),
        (dict(margin=-0.1), ValueError, "margin"),
        (dict(obstacles=[[1.0, 2.0]]), ValueError, "obstacles"),
        (dict(obstacles=[[5.0, 0.0, -1.0]]), ValueError, "radii"),
        (dict(workspace=((1.0, -4.0), (11.0, 4.0))), ValueError, "start"),
        (dict(workspace=((0.0, 0.0), (0.0, 1.0))), ValueError, "workspace"),
        (dict(dt=0.0), ValueError, "dt"),
    ],
)
def test_bad_input_raises_naming_argument(kwargs, exc, word):
    with pytest.raises(exc, match=word):
        make_trajectory_problem(vectorized=False, **kwargs)


def test_module_functions_agree_for_float_input(tp):
    z = tp.initial_particles(1, 9)[0]
    np.testing.assert_allclose(
        segment_circle_clearance(z, tp.start, tp.goal, tp.centres, tp.radii),
        tp.clearance_batch(z[None])[0][0], atol=1e-12,
    )


@pytest.mark.parametrize("T", [1, 2])
def test_batch_matches_autodiff_for_tiny_T(T):
    prob = make_trajectory_problem(num_waypoints=T)
    X = prob.initial_particles(4, 8) + np.random.default_rng(8).normal(0, 1.0, (4, 2 * T))
    vals, jac = prob.clearance_batch(X)
    assert jac.shape == (4, (T + 1) * 7, 2 * T)
    for i, z in enumerate(X):
        v_ad, J_ad = _drake_autodiff(prob.clearance_binding, z)
        np.testing.assert_allclose(v_ad, vals[i], atol=1e-10)
        np.testing.assert_allclose(J_ad, jac[i], atol=1e-10)
