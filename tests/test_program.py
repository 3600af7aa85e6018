"""ProgramAdapter: reading a whole MathematicalProgram, the h/g/box mapping, validation."""
import numpy as np
import pydrake.symbolic as sym
import pytest
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import BoundingBoxConstraint, MathematicalProgram

from drake_svgd.evaluators import AddVectorizedCost
from drake_svgd.program import ProgramAdapter
from drake_svgd.stein.problem import BatchedProblem, max_violation

N = 7
TOL = 1e-10


def particles(d, n=N, seed=0, scale=1.0):
    return np.random.default_rng(seed).uniform(-scale, scale, (n, d))


def drake_ad(prog, binding, x):
    y = prog.EvalBinding(binding, InitializeAutoDiff(x))
    return ExtractValue(y).reshape(-1), ExtractGradient(y)


def expected_rows(prog, x):
    """h, Jh, g, Jg, cost, dcost at one point from Drake alone, using the documented
    convention and order (per binding: equalities; upper rows then lower rows)."""
    d = x.size
    h, Jh, g, Jg = [], [], [], []
    for b in prog.GetAllConstraints():
        ev = b.evaluator()
        if isinstance(ev, BoundingBoxConstraint):
            continue
        c, J = drake_ad(prog, b, x)
        lb, ub = ev.lower_bound(), ev.upper_bound()
        for r in range(c.size):
            if lb[r] == ub[r]:
                h.append(c[r] - lb[r])
                Jh.append(J[r])
        for r in range(c.size):
            if lb[r] != ub[r] and np.isfinite(ub[r]):
                g.append(c[r] - ub[r])
                Jg.append(J[r])
        for r in range(c.size):
            if lb[r] != ub[r] and np.isfinite(lb[r]):
                g.append(lb[r] - c[r])
                Jg.append(-J[r])
    cost, dcost = 0.0, np.zeros(d)
    for b in prog.GetAllCosts():
        c, J = drake_ad(prog, b, x)
        cost += c[0]
        dcost += J[0]
    return (np.array(h), np.array(Jh).reshape(-1, d), np.array(g), np.array(Jg).reshape(-1, d),
            cost, dcost)


def mixed_program():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(5, "x")
    prog.AddCost(sym.sin(x[4]) + sym.exp(0.3 * x[1]) * x[0])           # ExpressionCost
    prog.AddQuadraticCost(np.diag([1.0, 2.0, 3.0]), np.ones(3), x[[3, 0, 2]])
    prog.AddL2NormCost(np.array([[1.0, 1.0]]), np.array([0.2]), x[[2, 2]])  # repeated var
    prog.AddLinearCost(x[1] - 2 * x[3] + 1)
    prog.AddCost(lambda z: z[0] * z[1] ** 2, x[[4, 1]], description="pycost")
    prog.AddConstraint(x[0] ** 2 + x[1] ** 2 <= 2)                      # QuadraticConstraint
    prog.AddConstraint(sym.sin(x[3]) * x[2] >= -0.5)                    # ExpressionConstraint
    prog.AddLinearConstraint(np.array([[1.0, 2.0, 0.0], [0.0, 1.0, 1.0], [1.0, 0.0, 1.0]]),
                             [0.0, -np.inf, -1.0], [0.0, 1.0, 1.0], x[[4, 2, 4]])
    prog.AddLinearEqualityConstraint(x[3] + x[1] == 0.25)
    prog.AddLorentzConeConstraint(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
                                  np.array([3.0, 0.0, 0.0]), x[[2, 0, 1]])
    prog.AddConstraint(lambda z: np.array([z[0] * z[1] - z[2]]), [-np.inf], [0.5],
                       x[[3, 4, 0]], description="pycon")
    prog.AddBoundingBoxConstraint(-2.0, 2.0, x)
    prog.AddBoundingBoxConstraint([-1.5, -3.0], [3.0, 1.0], x[[0, 1]])
    return prog, x


def test_mixed_program_matches_drake_binding_by_binding():
    prog, x = mixed_program()
    adapter = ProgramAdapter(prog)
    assert isinstance(adapter, BatchedProblem)
    kinds = adapter.kernel_kinds
    assert kinds["PyFunctionCost[0] 'pycost'"] == "generic"
    assert kinds["PyFunctionConstraint[0] 'pycon'"] == "generic"
    assert kinds["ExpressionCost[0] ''"] == "expression"
    assert kinds["QuadraticConstraint[0] ''"] == "quadratic"
    X = particles(5)
    e = adapter.evaluate(X)
    assert e.cost.shape == (N,) and e.cost_gradient.shape == (N, 5)
    assert e.equalities.shape == (N, adapter.num_equalities)
    assert e.inequality_jacobian.shape == (N, adapter.num_inequalities, 5)
    for i, xi in enumerate(X):
        h, Jh, g, Jg, c, dc = expected_rows(prog, xi)
        np.testing.assert_allclose(e.equalities[i], h, rtol=0, atol=TOL)
        np.testing.assert_allclose(e.equality_jacobian[i], Jh, rtol=0, atol=TOL)
        np.testing.assert_allclose(e.inequalities[i], g, rtol=0, atol=TOL)
        np.testing.assert_allclose(e.inequality_jacobian[i], Jg, rtol=0, atol=TOL)
        assert e.cost[i] == pytest.approx(c, abs=TOL)
        np.testing.assert_allclose(e.cost_gradient[i], dc, rtol=0, atol=TOL)


def test_mixed_program_without_gradients():
    prog, _ = mixed_program()
    adapter = ProgramAdapter(prog)
    X = particles(5, seed=2)
    a, b = adapter.evaluate(X), adapter.evaluate(X, gradients=False)
    assert not b.has_gradients and b.equality_jacobian is None and b.inequality_jacobian is None
    np.testing.assert_allclose(b.cost, a.cost, atol=TOL)
    np.testing.assert_allclose(b.equalities, a.equalities, atol=TOL)
    np.testing.assert_allclose(b.inequalities, a.inequalities, atol=TOL)



def test_equalities_alone_match_the_full_evaluation_and_skip_the_rest():
    # The mixed program has costs, inequality-only and equality bindings: evaluate_equalities
    # gives evaluate's h bit for bit, and a NaN planted in a cost does not reach it (the
    # cost is not evaluated), where the full evaluation raises on it.
    prog, _ = mixed_program()
    adapter = ProgramAdapter(prog)
    X = particles(adapter.num_vars, seed=3)
    h = adapter.evaluate_equalities(X)
    np.testing.assert_array_equal(h, adapter.evaluate(X, gradients=False).equalities)
    assert h.shape == (X.shape[0], adapter.num_equalities) and adapter.num_equalities > 0
    h_j, J = adapter.evaluate_equalities(X, gradients=True)
    np.testing.assert_array_equal(h_j, h)
    np.testing.assert_array_equal(J, adapter.evaluate(X).equality_jacobian)
    x = prog.decision_variables()
    prog.AddCost(lambda z: float("nan"), vars=x[:1])
    poisoned = ProgramAdapter(prog)
    np.testing.assert_array_equal(poisoned.evaluate_equalities(X), h)
    with pytest.raises(FloatingPointError):
        poisoned.evaluate(X, gradients=False)



def test_equality_jacobian_only_matches_the_full_evaluation():
    # jacobians="equalities": the values and the equality Jacobian of the full evaluation
    # bit for bit, no cost gradient or inequality Jacobian; an unknown choice is an error.
    prog, _ = mixed_program()
    adapter = ProgramAdapter(prog)
    X = particles(adapter.num_vars, seed=4)
    full = adapter.evaluate(X)
    part = adapter.evaluate(X, gradients=True, jacobians="equalities")
    for name in ("cost", "equalities", "inequalities", "equality_jacobian"):
        np.testing.assert_array_equal(getattr(part, name), getattr(full, name))
    assert part.cost_gradient is None and part.inequality_jacobian is None
    with pytest.raises(ValueError, match="jacobians"):
        adapter.evaluate(X, jacobians="costs")



def test_bindings_of_one_shape_share_autodiff_and_each_keeps_its_own_gradient():
    # Three Python-function bindings of one shape (2 variables, 1 output) take one AutoDiff
    # set-up together, on different variables: each gets its own value and gradient, in its
    # own columns, as Drake evaluates each alone.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    prog.AddCost(lambda z: z[0] ** 2 + 3.0 * z[1], vars=x[:2])
    prog.AddCost(lambda z: 0.0 * z[0] + 1.5, vars=x[1:])
    prog.AddCost(lambda z: z[0] * z[1], vars=[x[2], x[0]])
    adapter = ProgramAdapter(prog)
    assert set(adapter.kernel_kinds.values()) == {"generic"}
    X = particles(3, seed=5)
    E = adapter.evaluate(X)
    np.testing.assert_allclose(E.cost, X[:, 0] ** 2 + 3.0 * X[:, 1] + 1.5 + X[:, 2] * X[:, 0],
                               atol=TOL)
    expected = np.c_[2.0 * X[:, 0] + X[:, 2], np.full(len(X), 3.0), X[:, 0]]
    np.testing.assert_allclose(E.cost_gradient, expected, atol=TOL)

def test_bindings_on_the_same_variables_with_different_outputs_share_one_autodiff():
    # Two Python-function constraints on the same two variables, with 2 and 1 outputs, and
    # one on other variables: they share one AutoDiff set-up and extraction (the same rows
    # for the first two); each keeps its own values and Jacobian rows.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    inf = np.inf
    prog.AddConstraint(lambda z: np.array([z[0] * z[1], z[0] - z[1] ** 2]), lb=[-inf, -inf],
                       ub=[9, 9], vars=x[:2])
    prog.AddConstraint(lambda z: np.array([z[0] ** 2 + z[1]]), lb=[-inf], ub=[9], vars=x[:2])
    prog.AddConstraint(lambda z: np.array([3.0 * z[0] * z[1]]), lb=[-inf], ub=[9],
                       vars=[x[2], x[0]])
    adapter = ProgramAdapter(prog)
    X = particles(3, seed=6)
    E = adapter.evaluate(X)
    values = {}
    for binding in prog.GetAllConstraints():
        for row in X:
            z = row[[prog.FindDecisionVariableIndex(v) for v in binding.variables()]]
            values.setdefault(id(binding), []).append(binding.evaluator().Eval(z))
    direct = np.concatenate([np.array(v) for v in values.values()], axis=1)   # (n, 4)
    # One-sided rows (g = value - 9), in binding order.
    assert E.inequalities.shape[1] == 4
    np.testing.assert_allclose(E.inequalities, direct - 9.0, atol=TOL)
    x0, x1, x2 = X.T
    zero = np.zeros_like(x0)
    J = np.stack([np.c_[x1, x0, zero], np.c_[np.ones_like(x0), -2.0 * x1, zero],
                  np.c_[2.0 * x0, np.ones_like(x0), zero], np.c_[3.0 * x2, zero, 3.0 * x0]],
                 axis=1)
    np.testing.assert_allclose(E.inequality_jacobian, J, atol=TOL)


def test_row_mapping_equality_two_sided_one_sided_and_free():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    A = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, -1.0], [2.0, 0.0]])
    lb = [0.5, -1.0, -np.inf, 0.0, -np.inf]
    ub = [0.5, 2.0, 3.0, np.inf, np.inf]
    prog.AddLinearConstraint(A, lb, ub, x).evaluator().set_description("lin")
    adapter = ProgramAdapter(prog)
    assert adapter.num_equalities == 1 and adapter.num_inequalities == 4
    assert adapter.equality_names == ["LinearConstraint[0] 'lin' row 0"]
    assert adapter.inequality_names == [
        "LinearConstraint[0] 'lin' row 1 upper", "LinearConstraint[0] 'lin' row 2 upper",
        "LinearConstraint[0] 'lin' row 1 lower", "LinearConstraint[0] 'lin' row 3 lower"]
    X = np.array([[0.1, 0.7], [2.0, -3.0]])
    e = adapter.evaluate(X)
    c = X @ A.T
    np.testing.assert_allclose(e.equalities, c[:, [0]] - 0.5)
    np.testing.assert_allclose(e.inequalities,
                               np.stack([c[:, 1] - 2.0, c[:, 2] - 3.0, -1.0 - c[:, 1],
                                         0.0 - c[:, 3]], axis=1))
    np.testing.assert_allclose(e.inequality_jacobian[0], np.stack([A[1], A[2], -A[1], -A[3]]))
    np.testing.assert_allclose(e.equality_jacobian[1], A[[0]])


def test_scalar_names_have_no_row_suffix():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    b = prog.AddConstraint(x[0] ** 2 + x[1] ** 2 <= 2)
    b.evaluator().set_description("disk")
    prog.AddConstraint(sym.sin(x[0]) == 0.1)
    adapter = ProgramAdapter(prog)
    assert adapter.inequality_names == ["QuadraticConstraint[0] 'disk' upper"]
    assert adapter.equality_names == ["ExpressionConstraint[0] ''"]


def test_box_is_intersection_and_keeps_equal_bounds():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(4, "x")
    prog.AddBoundingBoxConstraint(-1.0, 1.0, x[[0, 1, 2]])
    prog.AddBoundingBoxConstraint([0.0, -5.0], [2.0, 0.5], x[[0, 1]])
    prog.AddBoundingBoxConstraint(0.3, 0.3, x[2])
    adapter = ProgramAdapter(prog, require_proper_target=False)   # x(3) is free
    np.testing.assert_array_equal(adapter.lower, [0.0, -1.0, 0.3, -np.inf])
    np.testing.assert_array_equal(adapter.upper, [1.0, 0.5, 0.3, np.inf])
    assert adapter.num_equalities == 0 and adapter.num_inequalities == 0
    X = np.array([[0.5, 0.0, 0.3, 9.0], [1.5, 0.0, 0.3, 0.0]])
    assert adapter.check_satisfied(X).tolist() == [True, False]
    e = adapter.evaluate(X)
    assert max_violation(e, X, adapter.lower, adapter.upper) == pytest.approx([0.0, 0.5])


def test_empty_box_raises_naming_variable():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "q")
    prog.AddBoundingBoxConstraint(0.0, 1.0, x)
    prog.AddBoundingBoxConstraint(2.0, 3.0, x[1])
    with pytest.raises(ValueError, match=r"variable q\(1\) \(index 1\) intersect to "
                                         r"lower=2.0 > upper=1.0"):
        ProgramAdapter(prog)


def test_infeasible_row_bounds_raise():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddConstraint(lambda z: np.array([z[0] * z[1]]), [np.inf], [np.inf], x,
                       description="atinf")
    with pytest.raises(ValueError, match=r"PyFunctionConstraint\[0\] 'atinf'.*infeasible"):
        ProgramAdapter(prog)


def test_binary_variable_raises_naming_it():
    prog = MathematicalProgram()
    prog.NewContinuousVariables(2, "x")
    prog.NewBinaryVariables(1, "flag")
    # (Drake itself refuses INTEGER decision variables, so BINARY is the case to pin.)
    with pytest.raises(ValueError, match=r"decision variable flag\(0\) \(index 2\) has type "
                                         r"BINARY; .*continuous variables only"):
        ProgramAdapter(prog)


def _add_psd(prog, x):
    prog.AddPositiveSemidefiniteConstraint(np.array([[x[0], x[1]], [x[1], x[2]]]))
    return "PositiveSemidefiniteConstraint"


def _add_lmi(prog, x):
    prog.AddLinearMatrixInequalityConstraint([np.eye(2)] * 4, x)
    return "LinearMatrixInequalityConstraint"


def _add_exp(prog, x):
    prog.AddExponentialConeConstraint(x[:3])
    return "ExponentialConeConstraint"


def _add_lcp(prog, x):
    prog.AddLinearComplementarityConstraint(np.eye(3), np.zeros(3), x[:3])
    return "LinearComplementarityConstraint"


@pytest.mark.parametrize("add", [_add_psd, _add_lmi, _add_lcp],
                         ids=["psd", "lmi", "lcp"])
def test_unsupported_constraint_raises_naming_binding(add):
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    name = add(prog, x)
    with pytest.raises(NotImplementedError,
                       match=rf"constraint {name}\[0\] '' \(evaluator {name}\) is not "
                             rf"supported.*supported: LinearCost"):
        ProgramAdapter(prog)


def test_psd_description_appears_in_message():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    b = prog.AddPositiveSemidefiniteConstraint(np.array([[x[0], x[1]], [x[1], x[2]]]))
    b.evaluator().set_description("gram")
    with pytest.raises(NotImplementedError, match=r"PositiveSemidefiniteConstraint\[0\] 'gram'"):
        ProgramAdapter(prog)


def test_nan_from_python_cost_raises_floating_point_error():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddCost(lambda z: z[0] * np.nan if z[1] > 0 else z[0], x, description="nancost")
    adapter = ProgramAdapter(prog)
    X = np.array([[1.0, -1.0], [1.0, 1.0]])
    with pytest.raises(FloatingPointError,
                       match=r"PyFunctionCost\[0\] 'nancost' \(evaluator PyFunctionCost, "
                             r"generic path\) returned a non-finite value nan at particle 1"):
        adapter.evaluate(X)
    with pytest.raises(FloatingPointError, match="'nancost'"):
        adapter.evaluate(X, gradients=False)


def test_infinite_gradient_raises_naming_variable():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddConstraint(sym.sqrt(x[1]) <= 1.0)
    adapter = ProgramAdapter(prog, require_proper_target=False)   # x(0) is free
    with pytest.raises(FloatingPointError, match=r"ExpressionConstraint\[0\] ''.*non-finite "
                                                 r"derivative inf w\.r\.t\. x\(1\)"):
        adapter.evaluate(np.array([[0.3, 0.0]]))


def test_check_satisfied_mirrors_drake():
    prog, _ = mixed_program()
    adapter = ProgramAdapter(prog)
    # feasible points are rare in the mixed program; use a simpler one plus a few exact ones
    prog2 = MathematicalProgram()
    y = prog2.NewContinuousVariables(3, "y")
    prog2.AddConstraint(y[0] ** 2 + y[1] ** 2 <= 1)
    prog2.AddConstraint(sym.sin(y[2]) >= -0.2)
    prog2.AddLinearEqualityConstraint(y[0] - y[1] == 0.0)
    prog2.AddBoundingBoxConstraint(-0.9, 0.9, y)
    a2 = ProgramAdapter(prog2)
    X = particles(3, n=40, seed=4)
    X[:20, 1] = X[:20, 0]  # on the equality plane
    X[5] = [0.3, 0.3 + 1e-7, 0.1]  # equality violated by 1e-7: within tol
    X[6] = [0.3, 0.3 + 1e-5, 0.1]  # violated by 1e-5: outside tol
    for ad, p in ((a2, prog2), (adapter, prog)):
        Xp = X if p is prog2 else particles(5, n=40, seed=4)
        ours = ad.check_satisfied(Xp, tol=1e-6)
        theirs = [p.CheckSatisfied(p.GetAllConstraints(), xi, 1e-6) for xi in Xp]
        assert ours.tolist() == theirs
    ours = a2.check_satisfied(X)
    assert 0 < ours.sum() < len(X)
    assert ours[5] and not ours[6]


def test_per_binding_violation():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddConstraint(x[0] ** 2 + x[1] ** 2 <= 2).evaluator().set_description("disk")
    prog.AddLinearEqualityConstraint(x[0] - x[1] == 1.0)
    prog.AddBoundingBoxConstraint(-1.0, 1.0, x[0])
    v = ProgramAdapter(prog).per_binding_violation(np.array([2.0, 0.5]))
    assert v == pytest.approx({"QuadraticConstraint[0] 'disk'": 2.25,
                               "LinearEqualityConstraint[0] ''": 0.5, "box x(0)": 1.0})


def test_attributes_and_initial_guess():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    prog.SetInitialGuess(x[1], 0.25)
    adapter = ProgramAdapter(prog, require_proper_target=False)   # nothing but variables
    assert adapter.num_vars == 3
    assert [v.get_name() for v in adapter.decision_variables] == ["x(0)", "x(1)", "x(2)"]
    assert np.isnan(adapter.initial_guess[[0, 2]]).all() and adapter.initial_guess[1] == 0.25
    e = adapter.evaluate(np.zeros((4, 3)))
    assert e.cost.tolist() == [0.0] * 4
    assert e.equalities.shape == (4, 0) and e.inequality_jacobian.shape == (4, 0, 3)


def test_bad_X_shape_raises():
    prog, _ = mixed_program()
    adapter = ProgramAdapter(prog)
    with pytest.raises(ValueError, match=r"X must have shape \(n, 5\).*received \(5,\)"):
        adapter.evaluate(np.zeros(5))
    with pytest.raises(ValueError, match=r"received \(3, 4\)"):
        adapter.evaluate(np.zeros((3, 4)))


def test_non_finite_X_raises_naming_particle():
    prog, _ = mixed_program()
    adapter = ProgramAdapter(prog)
    X = particles(5)
    X[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"X\[3, 2\] \(particle 3, variable x\(2\)\) is nan"):
        adapter.evaluate(X)
    assert not adapter.check_satisfied(X)[3]  # Drake semantics: NaN is simply unsatisfied


def test_callers_X_is_not_modified():
    prog, _ = mixed_program()
    X = particles(5)
    X0 = X.copy()
    ProgramAdapter(prog).evaluate(X)
    np.testing.assert_array_equal(X, X0)


def test_repeated_variable_in_generic_binding_sums_columns():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddCost(lambda z: z[0] * z[1] + z[2], x[[1, 1, 0]])
    adapter = ProgramAdapter(prog)
    X = particles(2)
    e = adapter.evaluate(X)
    np.testing.assert_allclose(e.cost, X[:, 1] ** 2 + X[:, 0], atol=TOL)
    np.testing.assert_allclose(e.cost_gradient, np.stack([np.ones(N), 2 * X[:, 1]], 1),
                               atol=TOL)


def test_adapter_ignores_visualization_callbacks():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddVisualizationCallback(lambda z: None, x)
    prog.AddQuadraticCost(x[0] ** 2 + x[1] ** 2)
    adapter = ProgramAdapter(prog)
    np.testing.assert_allclose(adapter.evaluate(np.ones((1, 2))).cost, [2.0])


# ---- the accepted trial's evaluation serves the next step ---------------------------------
def counting_program():
    """A Python-function cost (generic path) that counts its AutoDiff and double calls,
    and a linear constraint (closed form)."""
    calls = {"autodiff": 0, "double": 0, "scale": 1.0}
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")

    def cost(z):
        calls["autodiff" if z.dtype == object else "double"] += 1
        return calls["scale"] * (z[0] ** 2 + 3.0 * z[1])

    prog.AddCost(cost, vars=x)
    prog.AddConstraint(x[0] + 2.0 * x[1] <= 1.0)
    return prog, calls


def test_gradients_are_free_with_per_particle_bindings_only():
    prog, _ = counting_program()
    assert ProgramAdapter(prog).gradients_are_free            # AutoDiff Eval
    closed = MathematicalProgram()
    x = closed.NewContinuousVariables(2, "x")
    closed.AddQuadraticCost(x[0] ** 2 + x[1] ** 2)
    closed.AddConstraint(x[0] + x[1] <= 1.0)
    assert not ProgramAdapter(closed).gradients_are_free       # closed forms only
    AddVectorizedCost(closed, lambda Z: (Z[:, 0], np.tile([1.0, 0.0], (Z.shape[0], 1))), x)
    assert ProgramAdapter(closed).gradients_are_free           # a batch function


@pytest.mark.parametrize("step_rule", ["line_search", "per_particle_line_search"])
def test_a_run_takes_the_accepted_trials_evaluation_and_moves_the_same(step_rule):
    # With free gradients every trial is an AutoDiff evaluation and none is repeated at
    # the accepted point; values-only trials (gradients_are_free=False) need one more
    # evaluation per accepted step. The particles must be the same to the bit: the
    # accepted trial's rows are the values the extra evaluation would compute.
    from drake_svgd import SvgdOptions
    from drake_svgd.solver import sample

    options = SvgdOptions(num_particles=8, max_steps=12, seed=0, method="Q",
                          step_rule=step_rule)
    runs = {}
    for free in (True, False):
        prog, calls = counting_program()
        adapter = ProgramAdapter(prog)
        adapter.gradients_are_free = free
        result = sample(adapter, None, options)
        runs[free] = (result, dict(calls))
    (free, free_calls), (paid, paid_calls) = runs[True], runs[False]
    np.testing.assert_array_equal(free.particles, paid.particles)
    assert free_calls["double"] == 8          # only the verdict at the end is values-only
    assert paid_calls["double"] > 8
    assert free.num_evaluations < paid.num_evaluations


def test_a_redrawn_objective_is_evaluated_afresh_after_each_before_step():
    # A before_step that changes the evaluator's state: the accepted trial's evaluation
    # is on the old objective, so the step after a redraw evaluates again; free and
    # values-only trials must then agree.
    from drake_svgd import SvgdOptions
    from drake_svgd.solver import sample

    results = []
    for free in (True, False):
        prog, calls = counting_program()

        def before_step(i, calls=calls):
            calls["scale"] = 1.0 + 0.1 * (i % 3)

        adapter = ProgramAdapter(prog)
        adapter.gradients_are_free = free
        options = SvgdOptions(num_particles=8, max_steps=6, seed=0, method="Q",
                              before_step=before_step)
        results.append(sample(adapter, None, options).particles)
    np.testing.assert_array_equal(results[0], results[1])


# --- exponential cone, PSD hint, huge boxes, improper targets ----------------------------

def _exp_cone_program():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(4, "x")
    A = np.array([[1.0, 0.5, 0.0, 0.2], [0.0, 1.0, 0.3, 0.0], [0.1, 0.0, 1.0, -0.4]])
    b = prog.AddExponentialConeConstraint(A, np.array([2.0, 1.5, 0.1]), x)
    b.evaluator().set_description("expcone")
    prog.AddBoundingBoxConstraint(-0.5, 0.5, x)
    return prog, b


def test_exponential_cone_matches_drake_binding_by_binding():
    prog, b = _exp_cone_program()
    adapter = ProgramAdapter(prog)
    assert adapter.kernel_kinds == {"ExponentialConeConstraint[0] 'expcone'": "exponential_cone"}
    # Both rows of Drake's output are >= 0: two lower inequality rows.
    assert adapter.num_inequalities == 2 and adapter.num_equalities == 0
    X = particles(4, scale=0.5)
    values, J = adapter.evaluate_binding(0, X)
    for k, x in enumerate(X):
        c, Jd = drake_ad(prog, b, x)
        np.testing.assert_allclose(values[k], c, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(J[k], Jd, rtol=1e-12, atol=1e-13)
    ev = adapter.evaluate(X)
    for k, x in enumerate(X):
        h, Jh, g, Jg, _, _ = expected_rows(prog, x)
        np.testing.assert_allclose(ev.inequalities[k], g, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(ev.inequality_jacobian[k], Jg, rtol=1e-12, atol=1e-13)


def test_exponential_cone_program_samples_feasible_particles():
    # A 1-D slice: z = (x0 + 2, 1, x1) so the cone is x0 + 2 >= exp(x1), in the box.
    from drake_svgd import SvgdOptions, SvgdSolver
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddExponentialConeConstraint(np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]]),
                                      np.array([2.0, 1.0, 0.0]), x)
    prog.AddBoundingBoxConstraint(-1.0, 1.0, x)
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=20, seed=0,
                                                        max_steps=300))
    X = result.GetParticles(x)
    assert result.feasible.all()
    assert all(prog.CheckSatisfied(prog.GetAllConstraints(), xk, 1e-6) for xk in X)


def test_psd_2x2_error_suggests_the_rotated_lorentz_cone():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    _add_psd(prog, x)
    with pytest.raises(NotImplementedError,
                       match=r"PositiveSemidefiniteConstraint\[0\].*a 2x2 PSD constraint "
                             r"\[\[a, b\], \[b, c\]\] is the rotated Lorentz cone "
                             r"a >= 0, c >= 0, a c >= b²: "
                             r"prog.AddRotatedLorentzConeConstraint\(\[a, c, b\]\)"):
        ProgramAdapter(prog)


def test_psd_3x3_error_has_no_cone_hint():
    prog = MathematicalProgram()
    X = prog.NewSymmetricContinuousVariables(3, "X")
    prog.AddPositiveSemidefiniteConstraint(X)
    with pytest.raises(NotImplementedError, match="PositiveSemidefiniteConstraint") as info:
        ProgramAdapter(prog)
    assert "rotated Lorentz" not in str(info.value)


def test_rotated_lorentz_cone_is_the_2x2_psd_set():
    # The hint's claim: [[a, b], [b, c]] PSD <=> (a, c, b) in Drake's rotated Lorentz cone.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    prog.AddRotatedLorentzConeConstraint(np.array([x[0], x[2], x[1]]))
    Y = particles(3, n=400, seed=4, scale=2.0)
    psd = np.array([np.linalg.eigvalsh([[a, b], [b, c]]).min() >= 0 for a, b, c in Y])
    assert 0 < psd.sum() < len(Y)
    np.testing.assert_array_equal(ProgramAdapter(prog).check_satisfied(Y, tol=0.0), psd)


@pytest.mark.parametrize("big", [1e308, np.finfo(float).max])
def test_box_whose_width_overflows_raises_naming_variable(big):
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddBoundingBoxConstraint(-1.0, 1.0, x[0])
    prog.AddBoundingBoxConstraint(-big, big, x[1])
    prog.AddQuadraticCost(x[0] ** 2 + x[1] ** 2)
    with pytest.raises(ValueError, match=r"box of x\(1\) \(index 1\) is \[-1e\+308, "
                                         r"1e\+308\]|box of x\(1\) \(index 1\) is \[-1.79"):
        ProgramAdapter(prog)
    with pytest.raises(ValueError, match=r"width overflows float64; use -inf/inf for an "
                                         r"unbounded side"):
        ProgramAdapter(prog)


def test_large_but_representable_box_works():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(1, "x")
    prog.AddBoundingBoxConstraint(-1e300, 1e300, x)
    prog.AddQuadraticCost(x[0] ** 2)
    assert ProgramAdapter(prog).upper[0] == 1e300


def test_unbounded_variable_in_no_binding_is_an_improper_target():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    prog.AddQuadraticCost(x[0] ** 2)
    prog.AddBoundingBoxConstraint(0.0, np.inf, x[2])
    with pytest.raises(ValueError, match=r"improper target.*x\(1\), x\(2\).*no cost and "
                                         r"no constraint.*bound them"):
        ProgramAdapter(prog)


def test_no_cost_and_no_constraint_on_free_variables_is_improper():
    prog = MathematicalProgram()
    prog.NewContinuousVariables(2, "y")
    with pytest.raises(ValueError, match=r"improper target.*y\(0\), y\(1\)"):
        ProgramAdapter(prog)
    ProgramAdapter(prog, require_proper_target=False)   # evaluating is still possible


def test_no_cost_with_constraints_or_box_is_accepted():
    # Uniform on the feasible set: a constraint may bound the variables (the adapter cannot
    # prove it does not), and a box surely does.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    prog.AddConstraint(x[0] ** 2 + x[1] ** 2 <= 1.0)
    prog.AddBoundingBoxConstraint(-1.0, 1.0, x[2])
    adapter = ProgramAdapter(prog)
    assert adapter.num_inequalities == 1 and not adapter.cost_names


def test_constant_jacobian_rows_equal_the_same_rows_evaluated_per_particle():
    # The linear bindings' constant Jacobians are signed and broadcast into place once; the
    # same rows written as a generic Python constraint (Drake's autodiff of A v is A
    # exactly) are evaluated per particle. Both must give identical Jacobians, bit for bit:
    # two-sided, one-sided and equality rows, and a repeated variable.
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(5, 6)), rng.normal(size=(3, 4))
    lb_a, ub_a = -np.ones(5), np.array([1.0, 1.0, np.inf, 1.0, 1.0])
    lb_b, ub_b = np.array([0.0, -1.0, -np.inf]), np.array([0.0, 1.0, 2.0])

    def program(linear: bool):
        prog = MathematicalProgram()
        x = prog.NewContinuousVariables(6, "x")
        prog.AddQuadraticCost(np.eye(6), np.zeros(6), x)
        vb = [x[0], x[2], x[0], x[3]]
        if linear:
            prog.AddLinearConstraint(A, lb_a, ub_a, x)
            prog.AddLinearConstraint(B, lb_b, ub_b, vb)
        else:
            prog.AddConstraint(lambda v: A @ v, lb_a, ub_a, x)
            prog.AddConstraint(lambda v: B @ v, lb_b, ub_b, vb)
        return ProgramAdapter(prog)

    X = rng.normal(size=(7, 6))
    fast, reference = program(True).evaluate(X), program(False).evaluate(X)
    assert fast.inequality_jacobian.shape == (7, 4 + 5 + 2 + 1, 6)   # upper, lower rows
    # Values: the linear kernel's matmul and the autodiff sum round differently.
    np.testing.assert_allclose(fast.inequalities, reference.inequalities, rtol=1e-13,
                               atol=1e-13)
    np.testing.assert_allclose(fast.equalities, reference.equalities, rtol=1e-13, atol=1e-13)
    assert np.array_equal(fast.equality_jacobian, reference.equality_jacobian)
    assert np.array_equal(fast.inequality_jacobian, reference.inequality_jacobian)
    # All constraints linear: one (m, d) matrix, broadcast (no per-particle storage).
    assert fast.inequality_jacobian.strides[0] == fast.equality_jacobian.strides[0] == 0
    assert reference.inequality_jacobian.strides[0] != 0


def test_dense_two_sided_rows_are_the_binding_jacobian_and_its_negation():
    # lb < c(x) < ub gives an upper row c - ub and a lower row lb - c: Jacobians J and -J,
    # taken straight into the (n, m, d) array; the binding's own Jacobian (evaluate_binding
    # scatters it column by column) must match bit for bit.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    prog.AddConstraint(lambda v: np.array([v[0] * v[1], v[2] ** 2]), [-1.0, -1.0], [1.0, 1.0],
                       x)
    adapter = ProgramAdapter(prog)
    X = np.random.default_rng(1).normal(size=(4, 3))
    E = adapter.evaluate(X)
    _, J = adapter.evaluate_binding(0, X)
    assert np.array_equal(E.inequality_jacobian, np.concatenate([J, -J], axis=1))
    assert np.any(J != 0.0)


def test_smoothed_lorentz_cone_contains_the_exact_one_and_the_solve_ends_exact():
    # x0 >= |(x1, x2)|: smoothed by delta the value is x0 - (sqrt(r^2 + delta^2) - delta),
    # never below the exact x0 - r (a superset of the cone), equal to x0 on the axis with a
    # finite gradient there (no kink); a Solve smooths only while particles move, so the
    # adapter is exact again afterwards and the verdict is the exact cone's.
    from drake_svgd import SvgdOptions, SvgdSolver

    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    prog.AddLorentzConeConstraint(np.eye(3), np.zeros(3), x)
    prog.AddBoundingBoxConstraint(-2.0, 2.0, x)
    prog.AddQuadraticCost(np.eye(3), np.zeros(3), x)
    adapter = ProgramAdapter(prog)
    X = np.array([[-0.2, 0.0, 0.0], [0.5, 0.3, -0.4], [1.0, 2.0, 0.0]])
    exact = adapter.evaluate(X, gradients=False).inequalities
    adapter.smooth_cones(1e-3)
    E = adapter.evaluate(X, gradients=True)
    assert np.all(E.inequalities <= exact + 1e-15)          # g <= 0 form: smaller g
    assert np.all(exact - E.inequalities <= 1e-3 + 1e-15)
    assert np.all(np.isfinite(E.inequality_jacobian))
    np.testing.assert_allclose(E.inequality_jacobian[0, 0, 1:], 0.0)
    adapter.smooth_cones(0.0)
    np.testing.assert_array_equal(adapter.evaluate(X, gradients=False).inequalities, exact)
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=20, alpha=1.0, seed=0))
    x0, rest = result.particles[:, 0], np.linalg.norm(result.particles[:, 1:], axis=1)
    assert np.all(x0 - rest >= -1e-6) and result.is_success()


def _rows_binding_by_binding(adapter, X, gradients):
    """h and its Jacobian assembled from each binding's own per-particle evaluation."""
    n = X.shape[0]
    h = np.zeros((n, adapter.num_equalities))
    Jh = np.zeros((n, adapter.num_equalities, adapter.num_vars))
    for i, e in enumerate(adapter._constraints):
        vals, J = adapter.evaluate_binding(i, X, gradients=gradients)
        rows = slice(e.h0, e.h0 + e.eq_sel.size)
        h[:, rows] = vals[:, e.eq_sel] + e.eq_off
        if gradients:
            Jh[:, rows] = J[:, e.eq_sel]
    return h, Jh


def test_batched_collocation_bindings_equal_each_binding_evaluated_alone():
    # DirectCollocation: 20 collocation bindings on 7 variables each are evaluated in one
    # batch (one gather, one AutoDiff set-up, one extraction). The same Eval calls on the
    # same inputs: values and Jacobian rows equal each binding's own evaluation bit for
    # bit, with and without gradients, and for the equality rows alone.
    from drake_svgd.problems.drake_programs import make_pendulum_swingup
    program = make_pendulum_swingup(num_knots=6)
    adapter = ProgramAdapter(program.prog)
    X = program.draw_starts(4, np.random.default_rng(0))
    h, Jh = _rows_binding_by_binding(adapter, X, gradients=True)
    E = adapter.evaluate(X)
    np.testing.assert_array_equal(E.equalities, h)
    np.testing.assert_array_equal(E.equality_jacobian, Jh)
    np.testing.assert_array_equal(adapter.evaluate(X, gradients=False).equalities, h)
    h_alone, Jh_alone = adapter.evaluate_equalities(X, gradients=True)
    np.testing.assert_array_equal(h_alone, h)
    np.testing.assert_array_equal(Jh_alone, Jh)
    np.testing.assert_array_equal(adapter.evaluate_equalities(X), h)
    # The running costs (bare Cost bindings on the AutoDiff path): the sum of each alone.
    cost = sum(adapter.evaluate_binding(i, X, cost=True)[0][:, 0]
               for i in range(len(adapter.cost_bindings)))
    np.testing.assert_allclose(E.cost, cost, rtol=1e-14)


def test_a_non_finite_output_inside_a_batch_names_its_binding_and_particle():
    # Two Python constraints of one shape (one batch); the second is NaN where x0 > 0.5,
    # which only particle 2 is: the error names that binding and particle 2.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddConstraint(lambda z: np.array([z[0] + z[1]]), lb=[-1.0], ub=[1.0], vars=x,
                       description="sum")
    prog.AddConstraint(lambda z: np.array([z[0] * z[1] + (np.nan if z[0].value() > 0.5
                                                          else 0.0)]),
                       lb=[-1.0], ub=[1.0], vars=x, description="product")
    adapter = ProgramAdapter(prog)
    X = np.array([[0.1, 0.2], [0.3, -0.1], [0.9, 0.4]])
    with pytest.raises(FloatingPointError, match=r"'product'.* at particle 2"):
        adapter.evaluate(X)


def test_evaluate_constraints_gives_the_rows_without_evaluating_the_costs():
    # A restoration needs the constraint rows and their Jacobians only: the same values as
    # the full evaluation, the cost left at 0 with no gradient, and the cost bindings not
    # called at all (a Python cost that counts its calls).
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    calls = []

    def cost(z):
        calls.append(1)
        return z[0] ** 2 + z[1]
    prog.AddCost(cost, vars=x)
    prog.AddConstraint(lambda z: np.array([z[0] * z[1]]), lb=[-1.0], ub=[1.0], vars=x)
    prog.AddLinearEqualityConstraint(np.array([[1.0, 2.0]]), np.array([0.5]), x)
    adapter = ProgramAdapter(prog)
    X = particles(2, seed=9)
    full = adapter.evaluate(X)
    calls.clear()
    alone = adapter.evaluate_constraints(X)
    assert not calls
    np.testing.assert_array_equal(alone.equalities, full.equalities)
    np.testing.assert_array_equal(alone.inequalities, full.inequalities)
    np.testing.assert_array_equal(alone.equality_jacobian, full.equality_jacobian)
    np.testing.assert_array_equal(alone.inequality_jacobian, full.inequality_jacobian)
    assert np.all(alone.cost == 0.0) and alone.cost_gradient is None
