"""Per-binding-type kernels and vectorised evaluators against Drake's own AutoDiff evaluation.

Real pydrake throughout: every reference value is ``prog.EvalBinding(binding,
InitializeAutoDiff(x))`` at the same particle.
"""
import gc

import numpy as np
import pydrake.symbolic as sym
import pytest
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import (
    ExpressionCost,
    L1NormCost,
    LInfNormCost,
    LorentzConeConstraint,
    MathematicalProgram,
    PerspectiveQuadraticCost,
    QuadraticConstraint,
)

from drake_svgd.evaluators import (
    AddVectorizedConstraint,
    AddVectorizedCost,
    attach_vectorized_evaluator,
    detach_vectorized_evaluator,
    get_vectorized_evaluator,
    make_kernel,
)
from drake_svgd.program import ProgramAdapter


def _adapter(prog):
    # Binding-level tests: the programs have variables no binding touches (an improper
    # target to sample, fine to evaluate).
    return ProgramAdapter(prog, require_proper_target=False)

N = 7
TOL = 1e-10


def particles(d, n=N, seed=0, scale=1.0):
    return np.random.default_rng(seed).uniform(-scale, scale, (n, d))


def drake_reference(prog, binding, x):
    y = prog.EvalBinding(binding, InitializeAutoDiff(x))
    return ExtractValue(y).reshape(-1), ExtractGradient(y)


def assert_binding_matches(prog, adapter, X, index, cost):
    binding = (adapter.cost_bindings if cost else adapter.constraint_bindings)[index]
    vals, J = adapter.evaluate_binding(index, X, cost=cost)
    vals_nograd, none = adapter.evaluate_binding(index, X, gradients=False, cost=cost)
    assert none is None
    np.testing.assert_allclose(vals_nograd, vals, rtol=0, atol=TOL)
    for i, x in enumerate(X):
        v_ref, J_ref = drake_reference(prog, binding, x)
        np.testing.assert_allclose(vals[i], v_ref, rtol=0, atol=TOL, err_msg=f"particle {i}")
        np.testing.assert_allclose(J[i], J_ref, rtol=0, atol=TOL, err_msg=f"particle {i}")


def _prog(d=4):
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(d, "x")
    return prog, x


# Each builder adds exactly one binding (cost or constraint) to a 4-variable program, with
# the variables out of order and, where Drake allows it, one variable repeated.
def b_linear_cost(prog, x):
    return prog.AddLinearCost(np.array([1.0, -2.0, 0.5]), 3.0, x[[2, 0, 2]])


def b_quadratic_cost(prog, x):
    Q = np.array([[2.0, 1.0, 0.0], [-0.5, 1.0, 0.3], [0.0, 0.7, 3.0]])  # not symmetric
    return prog.AddQuadraticCost(Q, np.array([0.1, -0.2, 0.3]), 1.5, x[[3, 1, 0]])


def b_l2norm_cost(prog, x):
    A = np.array([[1.0, 2.0, 0.0], [0.0, -1.0, 1.0]])
    return prog.AddL2NormCost(A, np.array([0.3, -0.1]), x[[1, 3, 1]])


def b_l1norm_cost(prog, x):
    A = np.array([[1.0, 2.0, 0.0], [0.0, -1.0, 1.0]])
    return prog.AddCost(L1NormCost(A, np.array([0.3, -0.1])), x[[2, 0, 3]])


def b_linfnorm_cost(prog, x):
    A = np.array([[1.0, 2.0, 0.0], [0.0, -1.0, 1.0], [0.5, 0.5, 0.5]])
    return prog.AddCost(LInfNormCost(A, np.array([0.3, -0.1, 0.0])), x[[2, 0, 3]])


def b_perspective_cost(prog, x):
    A = np.array([[0.1, 0.0, 0.2], [1.0, 2.0, 0.0], [0.0, -1.0, 1.0]])
    return prog.AddCost(PerspectiveQuadraticCost(A, np.array([3.0, 0.0, 0.5])), x[[3, 0, 1]])


def b_expression_cost(prog, x):
    return prog.AddCost(sym.sin(x[2]) * sym.exp(x[0]) + 3.0 * x[3] + sym.cos(x[0] * x[2]))


def b_python_cost(prog, x):
    return prog.AddCost(lambda z: z[0] ** 2 * z[1] + z[2], x[[3, 0, 3]], description="py")


def b_linear_constraint(prog, x):
    A = np.array([[1.0, 2.0, 0.0], [0.0, -1.0, 1.0]])
    return prog.AddLinearConstraint(A, [-1.0, 0.0], [1.0, np.inf], x[[3, 1, 3]])


def b_linear_equality(prog, x):
    return prog.AddLinearEqualityConstraint(np.array([[1.0, -1.0, 2.0]]), [0.5], x[[2, 0, 1]])


def b_quadratic_constraint(prog, x):
    return prog.AddConstraint(x[0] ** 2 + x[1] ** 2 <= 2)


def b_quadratic_constraint_direct(prog, x):
    Q = np.array([[2.0, 1.0, 0.0], [-0.5, 1.0, 0.3], [0.0, 0.7, -3.0]])
    return prog.AddConstraint(QuadraticConstraint(Q, np.array([1.0, 0.0, -1.0]), -1.0, 1.0),
                              x[[3, 1, 3]])


def _lorentz(eval_type):
    def build(prog, x):
        A = np.array([[0.2, 0.1, 0.0], [1.0, 2.0, 0.0], [0.0, -1.0, 1.0], [0.5, 0.0, 0.5]])
        return prog.AddConstraint(LorentzConeConstraint(A, np.array([1.0, 0.1, 0.0, -0.2]),
                                                        eval_type), x[[1, 3, 1]])
    build.__name__ = f"b_lorentz_{eval_type.name}"
    return build


def b_rotated_lorentz(prog, x):
    A = np.array([[1.0, 0.0, 0.2], [0.0, 1.0, 0.1], [1.0, -1.0, 0.0], [0.3, 0.0, 2.0]])
    return prog.AddRotatedLorentzConeConstraint(A, np.array([1.0, 2.0, 0.0, 0.1]), x[[2, 0, 3]])


def b_expression_constraint(prog, x):
    return prog.AddConstraint(sym.sin(x[3]) * x[0] + sym.exp(x[1]) <= 0.5)


def b_python_constraint(prog, x):
    return prog.AddConstraint(lambda z: np.array([z[0] * z[1], np.sin(z[2]) + z[0]]),
                              [-1.0, 0.0], [1.0, 0.0], x[[2, 0, 2]], description="pyc")


CASES = [
    (b_linear_cost, True, "linear", "LinearCost"),
    (b_quadratic_cost, True, "quadratic", "QuadraticCost"),
    (b_l2norm_cost, True, "l2norm", "L2NormCost"),
    (b_l1norm_cost, True, "l1norm", "L1NormCost"),
    (b_linfnorm_cost, True, "linfnorm", "LInfNormCost"),
    (b_perspective_cost, True, "perspective_quadratic", "PerspectiveQuadraticCost"),
    (b_expression_cost, True, "expression", "ExpressionCost"),
    (b_python_cost, True, "generic", "PyFunctionCost"),
    (b_linear_constraint, False, "linear", "LinearConstraint"),
    (b_linear_equality, False, "linear", "LinearEqualityConstraint"),
    (b_quadratic_constraint, False, "quadratic", "QuadraticConstraint"),
    (b_quadratic_constraint_direct, False, "quadratic", "QuadraticConstraint"),
    (_lorentz(LorentzConeConstraint.EvalType.kConvex), False, "lorentz_cone",
     "LorentzConeConstraint"),
    (_lorentz(LorentzConeConstraint.EvalType.kConvexSmooth), False, "lorentz_cone",
     "LorentzConeConstraint"),
    (_lorentz(LorentzConeConstraint.EvalType.kNonconvex), False, "lorentz_cone",
     "LorentzConeConstraint"),
    (b_rotated_lorentz, False, "rotated_lorentz_cone", "RotatedLorentzConeConstraint"),
    (b_expression_constraint, False, "expression", "ExpressionConstraint"),
    (b_python_constraint, False, "generic", "PyFunctionConstraint"),
]


@pytest.mark.parametrize("builder,cost,kind,type_name", CASES,
                         ids=[c[0].__name__ for c in CASES])
def test_binding_matches_drake_autodiff(builder, cost, kind, type_name):
    prog, x = _prog()
    binding = builder(prog, x)
    assert type(binding.evaluator()).__name__ == type_name
    adapter = _adapter(prog)
    assert list(adapter.kernel_kinds.values()) == [kind]
    assert_binding_matches(prog, adapter, particles(4), 0, cost)


def test_drake_symmetrises_quadratic_Q():
    """The kernels symmetrise Q themselves; this pins that Drake hands back (Q + Qᵀ)/2."""
    prog, x = _prog()
    Q = np.array([[2.0, 1.0, 0.0], [-0.5, 1.0, 0.3], [0.0, 0.7, 3.0]])
    b = b_quadratic_cost(prog, x)
    np.testing.assert_allclose(b.evaluator().Q(), 0.5 * (Q + Q.T))
    c = QuadraticConstraint(Q, np.zeros(3), -1.0, 1.0)
    np.testing.assert_allclose(c.Q(), 0.5 * (Q + Q.T))


def test_symbolic_quadratic_inequality_arrives_as_quadratic_constraint():
    prog, x = _prog(2)
    b = prog.AddConstraint(x[0] ** 2 + x[1] ** 2 <= 2)
    assert isinstance(b.evaluator(), QuadraticConstraint)
    adapter = _adapter(prog)
    X = np.array([[1.0, 1.0], [0.5, -0.5], [2.0, 0.0]])
    e = adapter.evaluate(X)
    np.testing.assert_allclose(e.inequalities[:, 0], X[:, 0] ** 2 + X[:, 1] ** 2 - 2)
    np.testing.assert_allclose(e.inequality_jacobian[:, 0, :], 2 * X)


def test_expression_kernel_broadcasts_constant_entries():
    """d/dx3 of ``... + 3 x3`` is the constant 3: lambdify gives a scalar, we need (n,)."""
    prog, x = _prog()
    b_expression_cost(prog, x)
    kern = make_kernel(prog.GetAllCosts()[0])
    Z = particles(3)
    vals, J = kern(Z)
    assert vals.shape == (N, 1) and J.shape == (N, 1, 3)
    # kernel's local variable order is the evaluator's vars(); find x3's column.
    names = [v.get_name() for v in prog.GetAllCosts()[0].variables()]
    np.testing.assert_array_equal(J[:, 0, names.index("x(3)")], 3.0)


EXPRS = {
    "abs": (lambda x: sym.abs(x[0] * x[1]) + x[1] ** 2, "expression"),
    "min_max": (lambda x: sym.min(x[0], x[1]) * sym.max(x[0], 0.3 * x[1]), "expression"),
    "atan2_tanh": (lambda x: sym.atan2(x[0], x[1] + 2.0) + sym.tanh(x[0] * x[1]), "expression"),
    "if_then_else": (lambda x: sym.if_then_else(x[0] > 0, x[0] * x[1], sym.sin(x[1])),
                     "expression"),
    "log_sqrt_pow": (lambda x: sym.log(x[0] ** 2 + 1.0) * sym.sqrt(x[1] + 2.0)
                     + sym.pow(x[0] + 3.0, 1.5), "expression"),
    # floor has no useful SymPy derivative: must fall back to the generic AutoDiff path.
    "floor": (lambda x: sym.floor(3.0 * x[0]) * x[1] + x[1] ** 2, "generic"),
}


@pytest.mark.parametrize("key", list(EXPRS))
def test_expression_cost_functions_match_drake(key):
    build, kind = EXPRS[key]
    prog, x = _prog(2)
    prog.AddCost(build(x))
    adapter = _adapter(prog)
    assert list(adapter.kernel_kinds.values()) == [kind]
    assert_binding_matches(prog, adapter, particles(2, seed=3), 0, True)


def test_generic_without_gradients_uses_doubles():
    calls = []

    def f(z):
        calls.append(z.dtype)
        return z[0] * z[1]

    prog, x = _prog(2)
    prog.AddCost(f, x)
    adapter = _adapter(prog)
    X = particles(2)
    e = adapter.evaluate(X, gradients=False)
    assert e.cost_gradient is None
    np.testing.assert_allclose(e.cost, X[:, 0] * X[:, 1], atol=TOL)
    assert calls and all(dt == np.float64 for dt in calls)
    calls.clear()
    adapter.evaluate(X, gradients=True)
    assert calls and all(dt == np.dtype(object) for dt in calls)


# ---------------------------------------------------------------------------------------
# Vectorised user evaluators
# ---------------------------------------------------------------------------------------
def ring_batch(Z):
    """c(z) = [z0² + z1², z0 z1]  (n, 2), jacobian (n, 2, 2)."""
    vals = np.stack([Z[:, 0] ** 2 + Z[:, 1] ** 2, Z[:, 0] * Z[:, 1]], axis=1)
    J = np.empty((Z.shape[0], 2, 2))
    J[:, 0, 0], J[:, 0, 1] = 2 * Z[:, 0], 2 * Z[:, 1]
    J[:, 1, 0], J[:, 1, 1] = Z[:, 1], Z[:, 0]
    return vals, J


def ring_point(z):
    """Independent per-point version for Drake (works for float and AutoDiffXd)."""
    return np.array([z[0] * z[0] + z[1] * z[1], z[0] * z[1]])


def quartic_batch(Z):
    return (Z ** 4).sum(axis=1) + Z[:, 0] * Z[:, 2], 4 * Z ** 3 + np.stack(
        [Z[:, 2], np.zeros(len(Z)), Z[:, 0]], axis=1)


@pytest.mark.parametrize("explicit_func", [True, False])
def test_vectorized_constraint_matches_drake_autodiff(explicit_func):
    prog, x = _prog(4)
    calls = []

    def batch(Z):
        calls.append(Z.shape)
        return ring_batch(Z)

    b = AddVectorizedConstraint(prog, batch, [-np.inf, -0.5], [1.0, 0.5], x[[3, 1]],
                                func=ring_point if explicit_func else None,
                                description="ring")
    assert b.evaluator().get_description() == "ring"
    adapter = _adapter(prog)
    assert adapter.kernel_kinds == {"PyFunctionConstraint[0] 'ring'": "vectorized"}
    calls.clear()
    adapter.evaluate(particles(4))
    assert calls == [(N, 2)]  # one batched call per evaluation, not one per particle
    assert_binding_matches(prog, adapter, particles(4), 0, False)
    # Drake itself (CheckSatisfied calls func with doubles) agrees with the adapter.
    X = particles(4, seed=5, n=20, scale=0.8)
    ours = adapter.check_satisfied(X)
    theirs = [prog.CheckSatisfied(prog.GetAllConstraints(), xi, 1e-6) for xi in X]
    assert ours.tolist() == theirs and 0 < sum(theirs) < len(theirs)


@pytest.mark.parametrize("explicit_func", [True, False])
def test_vectorized_cost_matches_drake_autodiff(explicit_func):
    prog, x = _prog(4)

    def point(z):
        return (z ** 4).sum() + z[0] * z[2]

    AddVectorizedCost(prog, quartic_batch, x[[2, 0, 3]], func=point if explicit_func else None,
                      description="quartic")
    adapter = _adapter(prog)
    assert list(adapter.kernel_kinds.values()) == ["vectorized"]
    assert_binding_matches(prog, adapter, particles(4), 0, True)
    # float path of the auto-built func
    xs = particles(4)[0]
    assert prog.EvalBinding(prog.GetAllCosts()[0], xs)[0] == pytest.approx(
        quartic_batch(xs[[2, 0, 3]][None])[0][0], abs=TOL)


def test_vectorized_cost_accepts_2d_shapes():
    prog, x = _prog(3)

    def batch(Z):
        v, g = quartic_batch(Z)
        return v[:, None], g[:, None, :]

    AddVectorizedCost(prog, batch, x)
    adapter = _adapter(prog)
    assert_binding_matches(prog, adapter, particles(3), 0, True)


def test_registry_survives_deleting_user_references():
    prog, x = _prog(4)
    prog.AddConstraint(x[0] + x[1] <= 1.0)  # an unrelated binding before ours
    b = AddVectorizedConstraint(prog, ring_batch, [-np.inf, -0.5], [1.0, 0.5], x[[0, 2]])
    del b
    gc.collect()
    bindings = prog.GetAllConstraints()
    found = [get_vectorized_evaluator(bb.evaluator()) for bb in bindings]
    assert found.count(ring_batch) == 1 and found.count(None) == 1
    del bindings
    gc.collect()
    adapter = _adapter(prog)
    assert sorted(adapter.kernel_kinds.values()) == ["linear", "vectorized"]
    idx = [k for k in adapter.kernel_kinds].index("PyFunctionConstraint[0] ''")
    assert_binding_matches(prog, adapter, particles(4), idx, False)


def test_attach_to_existing_binding_and_detach():
    prog, x = _prog(2)
    b = prog.AddConstraint(ring_point, [-np.inf, -0.5], [1.0, 0.5], x)
    assert list(_adapter(prog).kernel_kinds.values()) == ["generic"]
    attach_vectorized_evaluator(b, ring_batch)
    adapter = _adapter(prog)
    assert list(adapter.kernel_kinds.values()) == ["vectorized"]
    assert_binding_matches(prog, adapter, particles(2), 0, False)
    detach_vectorized_evaluator(b)
    assert get_vectorized_evaluator(b.evaluator()) is None
    assert list(_adapter(prog).kernel_kinds.values()) == ["generic"]


def test_vectorized_registry_seen_by_cloned_program():
    prog, x = _prog(2)
    AddVectorizedConstraint(prog, ring_batch, [-np.inf, -0.5], [1.0, 0.5], x)
    clone = prog.Clone()
    assert list(_adapter(clone).kernel_kinds.values()) == ["vectorized"]


def test_bad_batch_func_jacobian_shape_is_named():
    prog, x = _prog(2)

    def bad(Z):
        v, J = ring_batch(Z)
        return v, J[:, 0, :]  # (n, 2) instead of (n, 2, 2)

    AddVectorizedConstraint(prog, bad, [-1.0, -1.0], [1.0, 1.0], x, func=ring_point,
                            description="badjac")
    adapter = _adapter(prog)
    with pytest.raises(ValueError, match=r"batch_func of PyFunctionConstraint\[0\] 'badjac' "
                                         r"returned a jacobian of shape \(7, 2\); "
                                         r"expected \(7, 2, 2\)"):
        adapter.evaluate(particles(2))


def test_bad_batch_func_value_shape_is_named():
    prog, x = _prog(3)
    AddVectorizedCost(prog, lambda Z: (Z, Z), x, func=lambda z: z[0], description="badval")
    adapter = _adapter(prog)
    with pytest.raises(ValueError, match=r"batch_func of PyFunctionCost\[0\] 'badval' returned "
                                         r"values of shape \(7, 3\); expected \(7, 1\) or "
                                         r"\(7,\)"):
        adapter.evaluate(particles(3))


def test_bad_batch_func_in_auto_built_func_raises_for_drake_too():
    prog, x = _prog(2)
    b = AddVectorizedConstraint(prog, lambda Z: (Z[:, :1], Z), [-1.0, -1.0], [1.0, 1.0], x,
                                description="auto")
    with pytest.raises(ValueError, match=r"vectorized constraint 'auto' returned values of "
                                         r"shape \(1, 1\); expected \(1, 2\)"):
        prog.EvalBinding(b, np.zeros(2))


def test_attach_rejects_non_callable():
    prog, x = _prog(2)
    b = prog.AddConstraint(ring_point, [-1.0, -1.0], [1.0, 1.0], x)
    with pytest.raises(TypeError, match="batch_func must be callable"):
        attach_vectorized_evaluator(b, 3.0)


def test_batch_func_cannot_modify_callers_particles():
    prog, x = _prog(2)

    def vandal(Z):
        out = ring_batch(Z)
        Z[:] = 99.0
        return out

    AddVectorizedConstraint(prog, vandal, [-1.0, -1.0], [1.0, 1.0], x, func=ring_point)
    adapter = _adapter(prog)
    X = particles(2)
    X0 = X.copy()
    adapter.evaluate(X)
    np.testing.assert_array_equal(X, X0)


# --- compiled expressions, polynomial costs, kinks on the generic path ------------------

def test_sympy_is_a_declared_dependency():
    import pathlib

    import tomllib
    pyproject = pathlib.Path(__file__).parents[1] / "pyproject.toml"
    deps = tomllib.loads(pyproject.read_text())["project"]["dependencies"]
    assert any(d.split(">")[0].split("=")[0].strip() == "sympy" for d in deps)


def test_expression_bindings_take_the_compiled_path():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    cost = prog.AddCost(sym.exp(0.3 * x[0]) * sym.cos(x[1]) + x[0] ** 4)
    con = prog.AddConstraint(sym.sin(x[0]) * x[1] + x[1] ** 3 <= 1.0)
    adapter = ProgramAdapter(prog)
    assert set(adapter.kernel_kinds.values()) == {"expression"}
    X = np.random.default_rng(2).uniform(-1, 1, (5, 2))
    for b, is_cost in ((cost, True), (con, False)):
        v, J = adapter.evaluate_binding(0, X, cost=is_cost)
        for k, xk in enumerate(X):
            y = prog.EvalBinding(b, InitializeAutoDiff(xk))
            np.testing.assert_allclose(v[k], ExtractValue(y).reshape(-1), rtol=1e-13)
            np.testing.assert_allclose(J[k], ExtractGradient(y), rtol=1e-12, atol=1e-14)


def test_polynomial_cost_above_degree_two():
    # Drake turns a degree-4 polynomial into a PolynomialCost whose polynomial pydrake does
    # not expose (a bare Cost, no symbolic Eval): its monomials are recovered from Drake's
    # values, and it matches the same polynomial compiled as an ExpressionCost (and Drake's
    # AutoDiff) to rounding, also far outside the points it was fitted on.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    e = x[0] ** 4 + x[0] * x[1] ** 3 + 1.0
    poly = prog.AddCost(e)
    assert "PolynomialCost" in str(poly)
    prog.AddCost(ExpressionCost(e), ExpressionCost(e).vars())
    adapter = ProgramAdapter(prog)
    assert list(adapter.kernel_kinds.values()) == ["polynomial", "expression"]
    X = np.random.default_rng(3).uniform(-10, 10, (4, 2))
    v0, J0 = adapter.evaluate_binding(0, X, cost=True)
    v1, J1 = adapter.evaluate_binding(1, X, cost=True)
    np.testing.assert_allclose(v0, v1, rtol=1e-12)
    np.testing.assert_allclose(J0, J1, rtol=1e-12)
    for k, xk in enumerate(X):
        y = prog.EvalBinding(poly, InitializeAutoDiff(xk))
        np.testing.assert_allclose(v0[k], ExtractValue(y).reshape(-1), rtol=1e-12)
        np.testing.assert_allclose(J0[k], ExtractGradient(y), rtol=1e-12)
    # The monomials found are the polynomial's own: x0^4, x0 x1^3 and the constant.
    kernel = adapter._costs[0].kernel
    terms = {tuple(E): c for E, c in zip(kernel._E.tolist(), kernel._C[:, 0])}
    assert set(terms) == {(4, 0), (1, 3), (0, 0)}
    np.testing.assert_allclose([terms[(4, 0)], terms[(1, 3)], terms[(0, 0)]], [1, 1, 1],
                               rtol=1e-12)


def test_a_polynomial_of_too_high_degree_stays_on_the_autodiff_path():
    # Degree 7 is above the fit's limit: no fit reproduces Drake's values, so the binding
    # keeps the exact per-particle AutoDiff path.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddCost(x[0] ** 7 + x[1] ** 3)
    adapter = ProgramAdapter(prog)
    assert list(adapter.kernel_kinds.values()) == ["generic"]


def _kink_program():
    # floor keeps SymPy's compiled path away, so abs is differentiated by Drake's AutoDiff.
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    b = prog.AddCost(sym.abs(x[0] - x[1]) + 0.5 * sym.floor(x[1]))
    b.evaluator().set_description("kink")
    return prog, x, b


def test_abs_at_its_kink_on_the_generic_path_gives_a_subgradient():
    prog, x, b = _kink_program()
    adapter = ProgramAdapter(prog)
    assert adapter.kernel_kinds == {"ExpressionCost[0] 'kink'": "generic"}
    X = np.array([[0.25, 0.25], [0.7, 0.2]])   # row 0 sits on the kink x0 = x1
    with pytest.raises(RuntimeError, match="NaN is detected during Symbolic computation"):
        prog.EvalBinding(b, InitializeAutoDiff(X[0]))   # Drake's own AutoDiff fails there
    v, J = adapter.evaluate_binding(0, X, cost=True)
    np.testing.assert_allclose(v[:, 0], [prog.EvalBinding(b, xk)[0] for xk in X], rtol=1e-15)
    # d|x0 - x1| is in {(s, -s): s in [-1, 1]}; floor's derivative is 0 away from integers.
    assert abs(J[0, 0, 0]) <= 1.0 and J[0, 0, 1] == pytest.approx(-J[0, 0, 0], abs=1e-9)
    y = prog.EvalBinding(b, InitializeAutoDiff(X[1]))
    np.testing.assert_array_equal(J[1], ExtractGradient(y))


def test_abs_at_its_kink_does_not_end_a_run():
    from drake_svgd import SvgdOptions, SvgdSolver
    prog, x, b = _kink_program()
    prog.AddBoundingBoxConstraint(-1.0, 1.0, x)
    X0 = np.tile([0.25, 0.25], (4, 1)) + np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.3],
                                                    [-0.2, 0.1]])
    result = SvgdSolver().Solve(prog, X0, SvgdOptions(method="Q", max_steps=5, seed=0))
    assert np.isfinite(result.costs).all()


def test_generic_failure_names_the_binding_and_particle():
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")

    def fragile(z):
        if (z[0].value() if hasattr(z[0], "value") else z[0]) > 0.5:
            raise RuntimeError("outside the model")
        return z[0] ** 2
    prog.AddCost(fragile, vars=x, description="fragile")
    adapter = ProgramAdapter(prog)
    X = np.array([[0.0, 0.0], [0.9, 0.0]])
    with pytest.raises(RuntimeError, match=r"binding PyFunctionCost\[0\] 'fragile' "
                                           r"\(generic path\) raised at particle 1: "
                                           r"RuntimeError: outside the model"):
        adapter.evaluate(X)
