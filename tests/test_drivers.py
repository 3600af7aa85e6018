"""Tests for drake_svgd.stein.drivers.run on plain-numpy CallbackProblem targets."""
import numpy as np
import pytest

from drake_svgd.stein.directions import DIRECTIONS
from drake_svgd.stein.drivers import (
    METHODS,
    Budget,
    InequalityBox,
    Parts,
    RecordParticles,
    run,
)
from drake_svgd.stein.formulations import (
    AugmentedLagrangian,
    LogBarrier,
    QuadraticPenalty,
    make_formulation,
)
from drake_svgd.stein.kernels import IndependentKernel, RBFKernel
from drake_svgd.stein.methods import Recipe
from drake_svgd.stein.preconditioners import GaussNewton, Identity, SecantCurvature
from drake_svgd.stein.problem import CallbackProblem
from drake_svgd.stein.step_size import (
    BacktrackingLineSearch,
    FixedStep,
    PerParticleLineSearch,
)
from drake_svgd.stein.stopping import DisplacementTest, StationarityTest

HISTORY_KEYS = {"outer_iteration", "gradient_steps", "inner_steps", "inner_converged",
                "feasible_fraction", "max_violation", "mean_cost", "step_size", "wall_time",
                "parameters", "first_feasible_step"}


def _quadratic_cost(centre):
    centre = np.asarray(centre, float)

    def cost(X):
        return 0.5 * np.sum((X - centre) ** 2, axis=1), X - centre

    return cost


def _equality_x0_is_2(X):
    # h(x) = x0 - 2, Jacobian (1, 0).
    return (X[:, 0] - 2.0)[:, None], np.tile([[[1.0, 0.0]]], (X.shape[0], 1, 1))


def _unit_disk(X):
    # g(x) = |x|^2 - 1 <= 0, Jacobian 2 x.
    return (np.sum(X * X, axis=1) - 1.0)[:, None], 2.0 * X[:, None, :]


def _run(problem, X0, formulation=None, kernel=None, step_rule=None, method="Q", alpha=1.0,
         tolerance=1e-6, inner_tolerance=1e-4, stationarity_tolerance=None, cost_hessian=None,
         box="project", record_particles=False, preconditioner=None, **budget):
    """``run`` with the parts built here: AL, RBF and the shared line search unless given;
    the displacement test, or the stationarity test when ``stationarity_tolerance`` is
    set; the Gauss-Newton metric of ``cost_hessian`` (or ``preconditioner``) when given;
    ``budget`` is
    :class:`Budget`'s fields."""
    stopping = (DisplacementTest(inner_tolerance) if stationarity_tolerance is None
                else StationarityTest(stationarity_tolerance))
    parts = Parts(direction=DIRECTIONS[method](),
                  formulation=formulation or AugmentedLagrangian(),
                  kernel=kernel or RBFKernel(), step_rule=step_rule or BacktrackingLineSearch(),
                  preconditioner=preconditioner or (Identity() if cost_hessian is None
                                                    else GaussNewton(cost_hessian)),
                  stopping=stopping, box=box)
    return run(problem, X0, parts, alpha=alpha, tolerance=tolerance, budget=Budget(**budget),
               observers=(RecordParticles(),) if record_particles else ())


@pytest.mark.parametrize("method", METHODS)
def test_constraint_term_enters_the_first_step_hand_value(method):
    # One particle at (1, 0.5): K = 1 and no repulsion, so both methods move along
    # phi = -grad f - grad L = -(x - 0) - 2 c (x0 - 2) e0. With c = 10, eps = 0.01:
    # x0' = 1 + 0.01 (-1 + 20) = 1.19 (toward x0 = 2); x1' = 0.5 - 0.005 = 0.495.
    # Without the constraint: x0' = 1 - 0.01 = 0.99 (away from it).
    cost = _quadratic_cost([0.0, 0.0])
    X0 = np.array([[1.0, 0.5]])
    with_h = CallbackProblem(2, cost, equalities=_equality_x0_is_2)
    without_h = CallbackProblem(2, cost)
    kwargs = dict(formulation=QuadraticPenalty(initial_penalty=10.0),
                  step_rule=FixedStep(0.01), method=method, max_steps=1)
    np.testing.assert_allclose(_run(with_h, X0, **kwargs).particles, [[1.19, 0.495]],
                               rtol=1e-14)
    np.testing.assert_allclose(_run(without_h, X0, **kwargs).particles, [[0.99, 0.495]],
                               rtol=1e-14)


@pytest.mark.parametrize("method", METHODS)
def test_huge_penalty_moves_infeasible_particles_toward_the_feasible_set(method):
    # Several particles near x0 = 1, target centred at 0, constraint x0 = 2. With c = 1e3 the
    # first (line-searched) step raises every x0; without the constraint every x0 falls.
    rng = np.random.default_rng(0)
    X0 = np.column_stack([1.0 + 0.05 * rng.normal(size=6), rng.normal(size=6)])
    cost = _quadratic_cost([0.0, 0.0])
    kwargs = dict(formulation=QuadraticPenalty(initial_penalty=1e3), method=method,
                  max_steps=1)
    out = _run(CallbackProblem(2, cost, equalities=_equality_x0_is_2), X0, **kwargs)
    assert np.all(out.particles[:, 0] > X0[:, 0])
    assert np.all(np.abs(out.particles[:, 0] - 2.0) < np.abs(X0[:, 0] - 2.0))
    out = _run(CallbackProblem(2, cost), X0, **kwargs)
    assert np.all(out.particles[:, 0] < X0[:, 0])


def _box_problem():
    # Target centred at (3, 3), box [-1, 1]^2: the box is what holds the particles.
    return CallbackProblem(2, _quadratic_cost([3.0, 3.0]), lower=-1.0, upper=1.0)


def test_q_method_projection_keeps_particles_in_the_box():
    rng = np.random.default_rng(1)
    X0 = rng.uniform(-0.9, 0.9, size=(10, 2))
    out = _run(_box_problem(), X0, formulation=QuadraticPenalty(), method="Q", max_steps=60)
    assert np.all(out.particles >= -1.0) and np.all(out.particles <= 1.0)
    assert np.any(out.particles == 1.0)  # the projection was active
    assert np.all(out.violation == 0.0)


@pytest.mark.parametrize("box", ["tanh", "sigmoid"])
def test_p_method_with_a_map_keeps_particles_strictly_inside(box):
    rng = np.random.default_rng(2)
    X0 = rng.uniform(-0.9, 0.9, size=(10, 2))
    out = _run(_box_problem(), X0, formulation=QuadraticPenalty(), method="p", box=box,
               max_steps=60)
    assert np.all(out.particles > -1.0) and np.all(out.particles < 1.0)
    # The pull toward (3, 3) moved them toward the upper corner.
    assert out.particles.mean() > X0.mean()


def test_inequality_box_adds_one_row_per_finite_side():
    # lower = (0, -inf, -1), upper = (inf, 2, 1): rows 0 - x0, -1 - x2, x1 - 2, x2 - 1.
    problem = CallbackProblem(3, _quadratic_cost([0.0, 0.0, 0.0]),
                              inequalities=lambda X: (X[:, :1] - 5.0,
                                                      np.tile([[[1.0, 0, 0]]], (len(X), 1, 1))),
                              lower=[0.0, -np.inf, -1.0], upper=[np.inf, 2.0, 1.0])
    wrapped = InequalityBox(problem)
    assert wrapped.num_inequalities == 1 + 4
    assert np.all(np.isinf(wrapped.lower)) and np.all(np.isinf(wrapped.upper))
    X = np.array([[0.5, 3.0, -2.0]])
    E = wrapped.evaluate(X)
    np.testing.assert_allclose(E.inequalities, [[0.5 - 5.0, -0.5, -1.0 + 2.0, 1.0, -3.0]])
    np.testing.assert_array_equal(E.inequality_jacobian[0],
                                  [[1, 0, 0], [-1, 0, 0], [0, 0, -1], [0, 1, 0], [0, 0, 1]])


def test_p_method_box_inequalities_formulation_sees_the_extra_rows():
    problem = CallbackProblem(2, _quadratic_cost([3.0, 3.0]), inequalities=_unit_disk,
                              lower=-1.0, upper=1.0)
    X0 = np.random.default_rng(3).uniform(-0.5, 0.5, size=(5, 2))
    out = _run(problem, X0, method="p", box="inequalities", max_steps=20)
    # 1 problem row + 4 box rows in the multipliers; the result shows the problem's rows only.
    assert out.params.gamma.shape == (1, 5)
    assert out.evaluation.inequalities.shape == (5, 1)
    assert out.evaluation.inequality_jacobian.shape == (5, 1, 2)


@pytest.mark.parametrize("method", METHODS)
def test_same_initial_particles_give_identical_runs(method):
    rng = np.random.default_rng(4)
    X0 = rng.normal(size=(12, 2))
    X0_before = X0.copy()
    problem = CallbackProblem(2, _quadratic_cost([0.5, 0.0]), inequalities=_unit_disk)
    first = _run(problem, X0, method=method, max_steps=40)
    second = _run(problem, X0.copy(), method=method, max_steps=40)
    assert np.array_equal(first.particles, second.particles)
    assert first.num_steps == second.num_steps
    assert np.array_equal(X0, X0_before)  # the caller's array is not changed


@pytest.mark.parametrize("step_rule", [BacktrackingLineSearch(), PerParticleLineSearch()])
def test_independent_q_method_converges_to_the_constrained_optimum(step_rule):
    # min |x - (2, 0)|^2 / 2 s.t. |x|^2 <= 1: optimum x* = (1, 0). KKT: x* - (2, 0) + gamma 2 x*
    # = 0 -> (-1, 0) + 2 gamma (1, 0) = 0 -> gamma = 1/2. With IndependentKernel the Q method
    # is n independent AL descents, so every particle goes there and every gamma to 1/2.
    rng = np.random.default_rng(5)
    X0 = rng.uniform(-0.7, 0.7, size=(6, 2))
    problem = CallbackProblem(2, _quadratic_cost([2.0, 0.0]), inequalities=_unit_disk)
    out = _run(problem, X0, kernel=IndependentKernel(), step_rule=step_rule, method="Q",
               tolerance=1e-8, max_steps=3000, inner_tolerance=1e-6)
    np.testing.assert_allclose(out.particles, np.tile([1.0, 0.0], (6, 1)), atol=1e-4)
    np.testing.assert_allclose(out.params.gamma, 0.5, atol=1e-3)
    assert np.all(out.violation <= 1e-8)


def test_history_has_one_entry_per_outer_iteration():
    problem = CallbackProblem(2, _quadratic_cost([2.0, 0.0]), inequalities=_unit_disk)
    X0 = np.random.default_rng(6).uniform(-0.5, 0.5, size=(5, 2))
    out = _run(problem, X0, method="Q", max_steps=200)
    assert len(out.history) == out.num_outer_iterations >= 2
    for k, entry in enumerate(out.history, start=1):
        assert set(entry) == HISTORY_KEYS
        assert entry["outer_iteration"] == k
        assert set(entry["parameters"]) == {"penalty", "max_abs_lambda", "max_gamma"}
    steps = [entry["gradient_steps"] for entry in out.history]
    assert steps == sorted(steps) and steps[-1] == out.num_steps
    assert sum(entry["inner_steps"] for entry in out.history) == out.num_steps
    # record_particles adds an entry 0 (the start) and the particles to every entry.
    out = _run(problem, X0, method="Q", max_steps=200, record_particles=True)
    assert len(out.history) == out.num_outer_iterations + 1
    assert out.history[0]["outer_iteration"] == 0
    np.testing.assert_array_equal(out.history[0]["particles"], X0)
    np.testing.assert_array_equal(out.history[-1]["particles"], out.particles)


def test_p_method_min_pooling_keeps_the_inequality_multiplier_at_zero():
    # x0 >= 0.5 written g = 0.5 - x0 <= 0, target centred at (-1, 0): particles are pulled
    # across the bound; one starts deep inside and stays feasible, so "min" pooling keeps
    # the shared gamma at 0 (see test_formulations for the algebra).
    def g(X):
        return (0.5 - X[:, 0])[:, None], np.tile([[[-1.0, 0.0]]], (X.shape[0], 1, 1))

    problem = CallbackProblem(2, _quadratic_cost([-1.0, 0.0]), inequalities=g)
    X0 = np.array([[0.0, 0.0], [0.2, 1.0], [5.0, 0.0], [0.4, -1.0]])
    out = _run(problem, X0, method="p", max_steps=100, max_outer_iterations=5,
               inner_max_steps=20)
    assert out.num_outer_iterations >= 3
    assert all(entry["parameters"]["max_gamma"] == 0.0 for entry in out.history)
    assert np.array_equal(out.params.gamma, [[0.0]])
    g_end = out.evaluation.inequalities
    assert np.any(g_end <= 0.0) and np.any(g_end > 0.0)  # mixed: the pooling decides
    # "max" pooling on the same run takes the most violated particle's candidate: gamma > 0.
    out = _run(problem, X0, method="p", max_steps=100, max_outer_iterations=5,
               inner_max_steps=20, formulation=AugmentedLagrangian(pooling="max"))
    assert out.params.gamma[0, 0] > 0.0


def test_nan_gradient_from_a_callback_raises():
    def cost(X):
        grad = X.copy()
        grad[1, 0] = np.nan
        return 0.5 * np.sum(X * X, axis=1), grad

    problem = CallbackProblem(2, cost)
    with pytest.raises(FloatingPointError, match=r"non-finite cost gradient at particles \[1\]"):
        _run(problem, np.ones((3, 2)), method="Q")


def test_nan_cost_raises():
    def cost(X):
        return np.full(X.shape[0], np.nan), X.copy()

    with pytest.raises(FloatingPointError, match="non-finite cost at particles"):
        _run(CallbackProblem(2, cost), np.ones((2, 2)), method="p")


def test_log_barrier_from_an_infeasible_start_raises():
    problem = CallbackProblem(2, _quadratic_cost([0.0, 0.0]), inequalities=_unit_disk)
    with pytest.raises(FloatingPointError, match="barrier evaluated outside its domain"):
        _run(problem, np.array([[2.0, 0.0], [0.0, 0.0]]), formulation=LogBarrier(), method="Q")


def test_unknown_method_raises():
    with pytest.raises(ValueError, match=r"`direction` must be one of \('Q', 'p'\), got 'q'"):
        Recipe("lower_case", direction="q")


def test_q_method_samples_a_gaussian_restricted_to_a_line():
    # Target: standard 2-D Gaussian restricted to x0 = x1. With u = (x0 + x1)/sqrt 2 and
    # v = (x0 - x1)/sqrt 2 independent N(0, 1), the restriction is v = 0, u ~ N(0, 1), so
    # x0 = x1 = u / sqrt 2 ~ N(0, 1/2): exact mean 0, std 1 along the line. An independent
    # exact sample (drawn below) confirms the reference numbers.
    # Start 200 particles far from the answer (mean u = 0.71, std 0.2) so that they must
    # travel and spread. The Q method's tangential update is then 1-D SVGD on N(0, 1); at
    # its fixed point, 1-D SVGD with a median-heuristic RBF kernel and 200 particles is
    # under-dispersed by ~1 %, and the driver stops on a small-displacement rule a little
    # before that. Margins: |mean| < 0.05 (5 % of sigma; the target is symmetric and SVGD is
    # deterministic, so there is no 1/sqrt(n) Monte Carlo error to allow for) and the std
    # within 5 % of 1 (several times the expected bias, well below the 20 % error of the
    # starting std or of a run that only projects onto the line).
    def line(X):
        return (X[:, 0] - X[:, 1])[:, None], np.tile([[[1.0, -1.0]]], (X.shape[0], 1, 1))

    problem = CallbackProblem(2, _quadratic_cost([0.0, 0.0]), equalities=line)
    rng = np.random.default_rng(7)
    X0 = np.array([1.5, -0.5]) + 0.2 * rng.normal(size=(200, 2))
    out = _run(problem, X0, formulation=make_formulation("augmented_lagrangian",
                                                         max_penalty=1e3),
               method="Q", tolerance=1e-5, max_steps=1000, inner_tolerance=1e-4)
    assert np.all(out.violation <= 1e-5)
    u = (out.particles[:, 0] + out.particles[:, 1]) / np.sqrt(2.0)
    exact = rng.normal(size=100_000)[:, None] / np.sqrt(2.0) * np.ones(2)  # exact sampler
    u_exact = (exact[:, 0] + exact[:, 1]) / np.sqrt(2.0)
    assert abs(u_exact.mean()) < 0.01 and abs(u_exact.std() - 1.0) < 0.01
    assert abs(u.mean()) < 0.05
    assert abs(u.std() - 1.0) < 0.05
    np.testing.assert_allclose(out.particles[:, 0].std(), 1.0 / np.sqrt(2.0), rtol=0.05)


# --- Opt-in Gauss-Newton metric (cost_hessian) and stationarity test ----------------------

def _stiff_problem():
    # f = x^T C x / 2 with C = diag(1000, 1) (condition 1e3), g = 1 - x0 - x1 <= 0 (linear).
    # Constrained optimum: C x = gamma (1, 1), x0 + x1 = 1 -> x = (1, 1000) / 1001.
    C = np.diag([1000.0, 1.0])

    def cost(X):
        return 0.5 * np.einsum("ni,ij,nj->n", X, C, X), X @ C

    def halfplane(X):
        return (1.0 - X[:, 0] - X[:, 1])[:, None], np.tile([[[-1.0, -1.0]]], (X.shape[0], 1, 1))

    return CallbackProblem(2, cost, inequalities=halfplane), C


@pytest.mark.parametrize("formulation", [AugmentedLagrangian(initial_penalty=0.1),
                                         QuadraticPenalty(initial_penalty=0.1,
                                                          max_penalty=1e12)])
def test_gauss_newton_metric_keeps_the_optimum_and_needs_far_fewer_steps(formulation):
    # Kernel off: every particle is an independent penalty descent, so all must reach the
    # constrained optimum; the metric changes the path, not the fixed point. Plain gradient
    # steps need ~ condition-number (1e3) steps per e-fold on the soft mode; Newton-like steps
    # a few per outer iteration. The 5x margin is far inside that gap.
    problem, C = _stiff_problem()
    X0 = np.random.default_rng(3).uniform(-1, 0, size=(4, 2))
    x_star = np.array([1.0, 1000.0]) / 1001.0
    common = dict(formulation=formulation, kernel=IndependentKernel(), method="Q",
                  alpha=1.0, tolerance=1e-8, max_steps=20000, max_outer_iterations=60)
    gn = _run(problem, X0, cost_hessian=C, stationarity_tolerance=1e-10, **common)
    assert gn.inner_converged and np.all(gn.violation <= 1e-8)
    np.testing.assert_allclose(gn.particles, np.tile(x_star, (4, 1)), atol=1e-6)
    plain = _run(problem, X0, inner_tolerance=1e-9, **common)
    assert gn.num_steps * 5 < plain.num_steps, (gn.num_steps, plain.num_steps)


def test_p_method_metric_is_the_linearisation_of_the_direction():
    # Quadratic cost, linear active constraints: the p method's direction is affine in a
    # common translation v of all particles (the RBF kernel only sees differences), and its
    # change is -M_i v. So M_i^-1 (phi(X + v) - phi(X)) must be -v for every particle.
    from drake_svgd.stein.kernels import stein_direction
    from drake_svgd.stein.preconditioners import gauss_newton_direction as _gauss_newton_direction
    problem, C = _stiff_problem()
    rng = np.random.default_rng(0)
    X = rng.uniform(-1.0, -0.5, size=(5, 2))           # all infeasible: the row is active
    v = np.array([0.01, -0.02])
    qp = QuadraticPenalty(initial_penalty=50.0)
    params = qp.init(1, 0, 1)
    kernel = RBFKernel()

    def phi(Xs):
        E = problem.evaluate(Xs)
        _, _, dL_dg = qp.evaluate(params, E.equalities, E.inequalities)
        grad_U = 2.0 * E.cost_gradient + np.einsum("nm,nmd->nd", dL_dg, E.inequality_jacobian)
        return stein_direction(kernel(Xs), -grad_U), E

    phi0, E0 = phi(X)
    phi1, _ = phi(X + v)
    A_cost = np.broadcast_to(2.0 * C, (X.shape[0],) + C.shape)
    step = _gauss_newton_direction(phi1 - phi0, A_cost, E0.equality_jacobian,
                                   E0.inequality_jacobian, qp, params, E0, kernel(X).matrix,
                                   is_q=False)
    np.testing.assert_allclose(step, -np.tile(v, (5, 1)), rtol=1e-6, atol=1e-10)


def test_first_feasible_step_is_exact():
    # g = x0 <= 0 from x0 = 1, no cost, fixed step: x0_k = (1 - 2 eps d)^k = 0.5^k with
    # eps d = 1/4, so x0 first drops to 1e-6 or below at k = 20 (0.5^20 = 9.5e-7).
    problem = CallbackProblem(1, lambda X: (np.zeros(X.shape[0]), np.zeros_like(X)),
                              inequalities=lambda X: (X.copy(), np.ones((X.shape[0], 1, 1))))
    out = _run(problem, np.ones((1, 1)), kernel=IndependentKernel(), step_rule=FixedStep(0.25),
               formulation=QuadraticPenalty(initial_penalty=1.0), method="Q", max_steps=30,
               inner_max_steps=30, inner_tolerance=1e-12)  # one inner loop: d stays 1
    assert out.history[-1]["first_feasible_step"] == 20


def test_gauss_newton_and_stationarity_settings_are_checked():
    problem, C = _stiff_problem()
    X0 = np.zeros((2, 2))
    with pytest.raises(ValueError, match=r"`cost_hessian` must be a symmetric positive "
                                         r"definite \(2, 2\)"):
        _run(problem, X0, cost_hessian=np.eye(3))
    with pytest.raises(ValueError, match="`stationarity_tolerance` must be positive"):
        _run(problem, X0, stationarity_tolerance=0.0)


class _RejectOneStep(BacktrackingLineSearch):
    """The shared line search, except that step ``reject_at`` sees a non-finite objective."""

    def __init__(self, reject_at, **kwargs):
        super().__init__(**kwargs)
        self.reject_at, self.infos = reject_at, []

    def step(self, state, X, phi, objective, *args, **kwargs):
        if len(self.infos) + 1 == self.reject_at:
            def objective(Z):
                return np.full(Z.shape[0], np.inf), None
        out = super().step(state, X, phi, objective, *args, **kwargs)
        self.infos.append(out[3])
        return out


@pytest.mark.parametrize("stationarity", [None, 1e-30])
def test_a_rejected_step_does_not_shrink_the_later_steps(stationarity):
    # One particle on f = |x - (3, 0)|^2 / 2 (no kernel, no constraints): the curvature test
    # accepts eps <= 1, so the steps double 0.1, 0.2, 0.4, 0.8 and stay at 0.8. Step 5 is
    # rejected (every trial non-finite): it ends the inner loop and the run goes on. The
    # step after it must again try 0.8 * 2 -> 0.8, not restart from the last trial of the
    # rejected step (~1e-13, before the fix) -- with either inner-loop test.
    rule = _RejectOneStep(reject_at=5, initial_step=0.1)
    problem = CallbackProblem(2, _quadratic_cost([3.0, 0.0]))
    _run(problem, np.zeros((1, 2)), kernel=IndependentKernel(), step_rule=rule, method="Q",
         max_steps=8, stationarity_tolerance=stationarity)
    accepted = [info.accepted for info in rule.infos]
    assert accepted == [True] * 4 + [False] + [True] * 3
    sizes = [info.step_size for info in rule.infos]
    assert sizes[5] == sizes[3] == 0.8 and sizes[6] == 0.8


def test_secant_curvature_satisfies_the_secant_equation_and_stays_bounded():
    # An indefinite cost Hessian (eigenvalues 3 and -1): a used pair is satisfied exactly
    # (B s = y); a pair with y far from s (cosine < 0.1, negative curvature included) is
    # skipped; B stays positive semidefinite with eigenvalues <= |H| / cosine = 30 (the
    # bound of the cautious update); a particle that did not move keeps its B.
    rng = np.random.default_rng(0)
    H = np.array([[1.0, 2.0], [2.0, 1.0]])
    secant = SecantCurvature()
    B = secant.init(3, 2)
    moved = np.array([True, True, False])
    used = 0
    for _ in range(200):
        s = rng.normal(size=(3, 2))
        y = s @ H
        B_new = secant.observe(B, s, y, moved)
        np.testing.assert_array_equal(B_new[2], 0.0)
        for i in (0, 1):
            cos = s[i] @ y[i] / np.linalg.norm(s[i]) / np.linalg.norm(y[i])
            if cos >= secant.cosine and s[i] @ B[i] @ s[i] > 0:
                np.testing.assert_allclose(B_new[i] @ s[i], y[i], rtol=1e-8, atol=1e-10)
                used += 1
            elif cos < secant.cosine:
                np.testing.assert_array_equal(B_new[i], B[i])
            eig = np.linalg.eigvalsh(B_new[i])
            assert eig[0] >= -1e-9 * max(1.0, eig[-1]) and eig[-1] <= 30.0 + 1e-9, eig
        B = B_new
    assert used > 50      # most random pairs pass the cosine test (~70 % for this H)


def test_secant_curvature_starts_from_the_curvature_along_the_first_step():
    # f = x0^2 + 50 x1^2 (Hessian diag(2, 100)); a first step along x0 sets B = 2 I (the
    # curvature along the step), not y y^T / s^T y.
    secant = SecantCurvature()
    B = secant.observe(secant.init(1, 2), np.array([[0.1, 0.0]]), np.array([[0.2, 0.0]]),
                       np.array([True]))
    np.testing.assert_allclose(B[0], 2.0 * np.eye(2))


def test_secant_metric_keeps_the_optimum_of_a_nonquadratic_cost():
    # f = sum(x^4)/4 + sum(x^2)/2 with x0 + x1 >= 1, kernel off: every particle must reach
    # the constrained optimum x0 = x1 = 1/2 (the metric changes the path, not the fixed
    # point), and in fewer steps than plain gradient steps with the same stopping test.
    def cost(X):
        return np.sum(X ** 4 / 4 + X ** 2 / 2, axis=1), X ** 3 + X

    def halfplane(X):
        return (1.0 - X[:, 0] - X[:, 1])[:, None], np.tile([[[-1.0, -1.0]]], (X.shape[0], 1, 1))

    problem = CallbackProblem(2, cost, inequalities=halfplane)
    X0 = np.random.default_rng(1).uniform(-2, 0, size=(4, 2))
    common = dict(formulation=QuadraticPenalty(initial_penalty=0.1, max_penalty=1e12),
                  kernel=IndependentKernel(), method="Q", alpha=1.0, tolerance=1e-8,
                  max_steps=20000, max_outer_iterations=60)
    parts_kw = dict(stationarity_tolerance=1e-10, **common)
    out = _run(problem, X0, preconditioner=GaussNewton(SecantCurvature()), **parts_kw)
    assert out.inner_converged and np.all(out.violation <= 1e-8)
    np.testing.assert_allclose(out.particles, 0.5, atol=1e-6)
    plain = _run(problem, X0, inner_tolerance=1e-9, **common)
    assert out.num_steps < plain.num_steps, (out.num_steps, plain.num_steps)


def _info(stationarity, accepted=True, final=True):
    from drake_svgd.stein.base import StepInfo
    return StepInfo(1.0, 1, accepted, 0.0, stationarity, 1, 0, 0.0, final)


def test_stationarity_test_ends_a_plateau_after_stall_steps():
    # Without stall_steps only the tolerance counts. With stall_steps = 3, a decrement that
    # stays within [0.5, 4] x its reference for 3 steps is quiet; halving it, or a rise by
    # more than 4x (a grown penalty), starts the count again; a rejected step is never quiet.
    X = np.zeros((2, 1))
    plain = StationarityTest(1e-3)
    state = plain.init()
    for _ in range(10):
        state, quiet = plain.update(state, _info(0.01), X)
        assert not quiet
    test = StationarityTest(1e-3, stall_steps=3)
    state = test.init()
    quiet_flags = []
    for value in (1.0, 0.9, 0.8, 0.7, 0.3, 0.3, 5.0, 4.0, 3.0, 3.0):
        state, quiet = test.update(state, _info(value), X)
        quiet_flags.append(quiet)
    assert quiet_flags == [False, False, False, True, False, False, False, False, False, True]
    assert not test.update(state, _info(3.0, accepted=False), X)[1]
    assert test.update(test.init(), _info(1e-4), X)[1]          # the tolerance, at once
    with pytest.raises(ValueError, match="stall_steps"):
        StationarityTest(1e-3, stall_steps=0)


def test_stationarity_test_is_looser_before_the_formulation_is_final():
    # early_tolerance applies to steps whose formulation is not at its limit (StepInfo.final
    # False: the penalty below its cap); at the limit, and without early_tolerance, only the
    # tolerance counts.
    X = np.zeros((2, 1))
    test = StationarityTest(1e-3, early_tolerance=1e-2)
    assert test.update(test.init(), _info(5e-3, final=False), X)[1]
    assert not test.update(test.init(), _info(5e-3, final=True), X)[1]
    assert not StationarityTest(1e-3).update(None, _info(5e-3, final=False), X)[1]
    assert not test.update(test.init(), _info(5e-3, accepted=False, final=False), X)[1]
    with pytest.raises(ValueError, match="early_tolerance"):
        StationarityTest(1e-3, early_tolerance=0.0)


def test_a_run_reports_whether_its_steps_ran_at_the_final_penalty():
    # The hybrid's penalty is alpha in its first stage and its cap in the second: the driver
    # marks the first stage's steps not final and the second's final.
    from drake_svgd.stein.drivers import build_step, init
    from drake_svgd.stein.methods import RECIPES
    from drake_svgd.stein.problem import CallbackProblem

    def cost(X):
        return 0.5 * np.sum(X * X, axis=1), X.copy()

    def circle(X):
        return (np.sum(X * X, axis=1) - 1.0)[:, None], 2.0 * X[:, None, :]

    problem = CallbackProblem(2, cost, equalities=circle)
    parts = RECIPES["hybrid"].parts(1.0)
    X0 = np.random.default_rng(0).normal(size=(10, 2))
    state, run_, _ = init(problem, X0, parts, 1.0)
    step = build_step(run_)
    _, info, _ = step(state)
    assert info.final is False
    capped = parts.formulation.update(parts.formulation.update(state.params, *(
        np.zeros((1, 1)), np.zeros((1, 0)))), np.zeros((1, 1)), np.zeros((1, 0)))
    assert parts.formulation.saturated(capped)
    _, info, _ = step(state._replace(params=capped))
    assert info.final is True


def test_at_cap_parts_move_the_particles_once_as_the_penalty_reaches_its_cap():
    # A quadratic penalty 1 -> 100 (cap) on a circle: the at_cap part runs once, on the
    # particles the first stage left (off the circle: the weak penalty lets the cost pull
    # them in, the repulsion out), and the second stage starts from what it returned (here:
    # on the circle).
    from drake_svgd.stein.finish import Restore
    from drake_svgd.stein.formulations import QuadraticPenalty
    from drake_svgd.stein.problem import CallbackProblem

    def cost(X):
        return 0.5 * np.sum(X * X, axis=1), X.copy()

    def circle(X):
        return (np.sum(X * X, axis=1) - 1.0)[:, None], 2.0 * X[:, None, :]

    calls = []

    def recording_restore(problem, X, tolerance, rng):
        X_new, report = Restore()(problem, X, tolerance, rng)
        calls.append((np.array(X), X_new))
        return X_new, report

    problem = CallbackProblem(2, cost, equalities=circle)
    formulation = QuadraticPenalty(initial_penalty=1.0, penalty_growth=100.0,
                                   max_penalty=100.0)
    parts = Parts(direction=DIRECTIONS["p"](), formulation=formulation, kernel=RBFKernel(),
                  step_rule=BacktrackingLineSearch(), stopping=StationarityTest(1e-3),
                  preconditioner=GaussNewton(np.eye(2)), at_cap=(recording_restore,))
    X0 = np.random.default_rng(0).normal(size=(20, 2))
    X0 /= np.linalg.norm(X0, axis=1, keepdims=True)
    out = run(problem, X0, parts, alpha=1.0, tolerance=1e-6,
              budget=Budget(max_outer_iterations=3), observers=(RecordParticles(),))
    assert len(calls) == 1
    before, after = calls[0]
    radius = np.linalg.norm(before, axis=1)
    assert np.abs(radius - 1.0).max() > 0.03    # the first stage's particles are off it
    np.testing.assert_allclose(np.linalg.norm(after, axis=1), 1.0, atol=1e-6)
    # The first outer iteration's history entry holds the particles before the part.
    np.testing.assert_array_equal(out.history[1]["particles"], before)
    assert [r["name"] for r in out.at_cap_reports] == ["restore"]
    assert out.at_cap_reports[0]["num_restored"] == 20


def test_a_coordinate_the_first_trial_pushes_through_a_bound_leaves_the_metric_solve():
    # One particle at (1e-4, 0.5), x0 >= 0, on h = x1 - x0 - 0.5 = 0 under a stiff penalty,
    # a linear cost pulling both coordinates down. The Gauss-Newton direction slides along
    # h: (-10, -10). Its first trial (eps 0.1) crosses x0 = 0; clipped there it keeps x1's
    # move and leaves h by ~1, so the shared step would shrink to what the bound allows
    # (eps ~1e-5). With x0 sent to the bound and the metric re-solved on x1 alone, the step
    # is the Newton step in x1 on the penalised line and passes at once.
    from drake_svgd.stein.drivers import build_step, init
    from drake_svgd.stein.formulations import QuadraticPenalty
    from drake_svgd.stein.problem import CallbackProblem

    def cost(X):
        return 10.0 * X.sum(axis=1), np.full_like(X, 10.0)

    def line(X):
        return (X[:, 1] - X[:, 0] - 0.5)[:, None], np.tile([[[-1.0, 1.0]]], (X.shape[0], 1, 1))

    problem = CallbackProblem(2, cost, equalities=line, lower=[0.0, -np.inf])
    parts = Parts(direction=DIRECTIONS["p"](), kernel=RBFKernel(),
                  formulation=QuadraticPenalty(initial_penalty=100.0, max_penalty=100.0),
                  step_rule=BacktrackingLineSearch(initial_step=0.1, growth=1.0,
                                                   particle_cap=1e6),
                  stopping=StationarityTest(1e-3), preconditioner=GaussNewton(np.eye(2)))
    state, run_, _ = init(problem, np.array([[1e-4, 0.5]]), parts, 1.0)
    new_state, info, _ = build_step(run_)(state)
    assert info.accepted and info.num_trials == 1 and info.step_size == pytest.approx(0.1)
    x = new_state.particles[0]
    assert x[0] == pytest.approx(0.0, abs=1e-15)        # on the bound
    # L = c h^2 (c = 100): U_1' = 10 + 2c h = 10 - 0.02, U_11'' = 1 (the metric's cost part)
    # + 2c.
    assert x[1] == pytest.approx(0.5 - 0.1 * (10.0 - 0.02) / 201.0, rel=1e-9)
