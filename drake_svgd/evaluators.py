"""Batched evaluation of MathematicalProgram bindings, one fast path per binding type.

Public entry points (signatures fixed; other modules already code against them):

    AddVectorizedCost(prog, batch_func, vars, func=None, description="") -> Binding[Cost]
    AddVectorizedConstraint(prog, batch_func, lb, ub, vars, func=None, description="")
        -> Binding[Constraint]
    attach_vectorized_evaluator(binding, batch_func) -> None

``batch_func(Z)`` takes ``Z`` of shape (n, k) (the binding's variables, in the order given)
and returns ``(values, jacobian)`` with shapes (n, m) and (n, m, k); for a cost ``m == 1``
and (n,), (n, k) are accepted too.

Kernels
-------
:func:`make_kernel` turns one binding into a :class:`BindingKernel`: a callable
``kernel(Z, gradients) -> (values (n, m), jacobian (n, m, k) or None)`` that evaluates the
binding's *evaluator output* ``c(z)`` (Drake's ``Eval``, before any bounds are applied) at all
``n`` rows of ``Z`` at once, in the binding's local variable order. Mapping to the program's
variables and to ``h``/``g`` rows is :mod:`drake_svgd.program`'s job.

Non-smooth points use a fixed subgradient: ``‖r‖`` (L2NormCost, Lorentz cones) has gradient
0 at ``r == 0``; ``|r_i|`` (L1NormCost, LInfNormCost) uses ``sign(0) == 0``; LInfNormCost
picks the first maximiser on ties. Drake's own AutoDiff may differ exactly at those points.
On the per-particle AutoDiff path, Drake's symbolic differentiation of ``abs`` (and other
kinks) fails exactly at the kink ("NaN is detected during Symbolic computation"); that
particle then gets Drake's double value and the AutoDiff gradient at a point nudged by
about 1e-9 along a fixed direction: a one-sided gradient, i.e. an element of the
subdifferential of a piecewise-smooth function.

A polynomial cost of degree above two (``prog.AddCost(x**4 + ...)``, and the running cost of
``DirectCollocation.AddRunningCost``, ``h u^2``) becomes Drake's PolynomialCost, whose
polynomial pydrake does not expose (the evaluator is a bare ``Cost`` without symbolic
evaluation). Its polynomial is recovered from Drake's own values (:class:`_PolynomialKernel`:
a least-squares fit on the monomials of the lowest degree, up to 6, that reproduces the
values, then checked against Drake's values and AutoDiff gradients at other points; the
coefficients are exact to about 1e-12 relative), and evaluated for all particles at once;
a polynomial that no such fit reproduces stays on the per-particle path. Adding it as
``prog.AddCost(ExpressionCost(e), ExpressionCost(e).vars())`` gives the compiled path.

How ``batch_func`` is associated with a binding
-----------------------------------------------
pybind11 returns the *same* Python wrapper object for a C++ evaluator for as long as one
wrapper is alive. :func:`attach_vectorized_evaluator` stores a strong reference to
``binding.evaluator()`` in a module-level registry keyed by ``id(wrapper)``; because the
wrapper is kept alive, every later ``prog.GetAllCosts()[i].evaluator()`` (or a cloned
program's) returns that very object and is found with ``registry[id(ev)].evaluator is ev``.
The registry keeps the evaluator (and ``batch_func``) alive for the life of the process;
:func:`detach_vectorized_evaluator` releases it.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple

import numpy as np
import scipy.sparse
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import (
    BoundingBoxConstraint,
    Constraint,
    Cost,
    ExponentialConeConstraint,
    ExpressionConstraint,
    ExpressionCost,
    L1NormCost,
    L2NormCost,
    LinearConstraint,
    LinearCost,
    LInfNormCost,
    LorentzConeConstraint,
    MathematicalProgram,
    PerspectiveQuadraticCost,
    QuadraticConstraint,
    QuadraticCost,
    RotatedLorentzConeConstraint,
)

__all__ = [
    "AddVectorizedCost",
    "AddVectorizedConstraint",
    "attach_vectorized_evaluator",
    "detach_vectorized_evaluator",
    "get_vectorized_evaluator",
    "BindingKernel",
    "make_kernel",
    "binding_label",
]

KernelOutput = Tuple[np.ndarray, Optional[np.ndarray]]


def binding_label(binding, index: Optional[int] = None) -> str:
    """Readable name of a binding for error messages: ``Type[i] 'description'``."""
    ev = binding.evaluator()
    tname = type(ev).__name__
    idx = "" if index is None else f"[{index}]"
    return f"{tname}{idx} '{ev.get_description()}'"


def _dense(M) -> np.ndarray:
    if scipy.sparse.issparse(M):
        return np.asarray(M.toarray(), dtype=float)
    return np.asarray(M, dtype=float)


# --------------------------------------------------------------------------------------
# Kernels
# --------------------------------------------------------------------------------------
class BindingKernel:
    """Vectorised evaluator of one binding's raw output ``c(z)``.

    Attributes
    ----------
    kind : str
        Which path is used ("linear", "quadratic", ..., "expression", "vectorized",
        "generic"); handy for tests and benchmarks.
    num_vars, num_outputs : int
        ``k`` and ``m``.
    constant_jacobian : bool
        True when the Jacobian does not depend on ``z`` (linear kernels).
    gradients_with_values : bool
        True when one call gives the Jacobian with the values at about the cost of the
        values (a batch function returns both; an AutoDiff ``Eval`` computes both in one
        pass), so asking for gradients at line-search trials is nearly free.
    """

    kind = "base"
    constant_jacobian = False
    gradients_with_values = False
    #: A constant term of the value that the kernel can leave out (``include_constant``):
    #: a cost's constant does not change exp(-alpha f) but swamps the differences a line
    #: search compares (1e15 + x^2 keeps about 0.1 of resolution on x^2).
    constant = 0.0
    include_constant = True
    #: Width delta of the smoothing of a kink (norm costs), 0 for the exact function.
    smoothing = 0.0

    def __init__(self, num_vars: int, num_outputs: int):
        self.num_vars = int(num_vars)
        self.num_outputs = int(num_outputs)

    def __call__(self, Z: np.ndarray, gradients: bool = True) -> KernelOutput:
        raise NotImplementedError


class _LinearCostKernel(BindingKernel):
    kind = "linear"
    constant_jacobian = True

    def __init__(self, ev: LinearCost):
        a = np.asarray(ev.a(), float).reshape(-1)
        super().__init__(a.size, 1)
        self._a = a
        self.constant = float(ev.b())

    def __call__(self, Z, gradients=True):
        n = Z.shape[0]
        vals = (Z @ self._a + (self.constant if self.include_constant else 0.0)).reshape(n, 1)
        J = np.broadcast_to(self._a, (n, 1, self.num_vars)) if gradients else None
        return vals, J


class _QuadraticCostKernel(BindingKernel):
    kind = "quadratic"

    def __init__(self, ev: QuadraticCost):
        Q = np.asarray(ev.Q(), float)
        super().__init__(Q.shape[0], 1)
        # Drake already symmetrises Q (tested); symmetrising again keeps us correct anyway.
        self._Q = 0.5 * (Q + Q.T)
        self._b = np.asarray(ev.b(), float).reshape(-1)
        self.constant = float(ev.c())

    def __call__(self, Z, gradients=True):
        n = Z.shape[0]
        QZ = Z @ self._Q
        c = self.constant if self.include_constant else 0.0
        vals = (0.5 * np.einsum("ij,ij->i", QZ, Z) + Z @ self._b + c).reshape(n, 1)
        J = (QZ + self._b)[:, None, :] if gradients else None
        return vals, J


class _AffineResidualKernel(BindingKernel):
    """Base for kernels of the form f(r) with r = A z + b."""

    def __init__(self, A, b, num_outputs: int):
        A = _dense(A)
        super().__init__(A.shape[1], num_outputs)
        self._A = A
        self._AT = np.ascontiguousarray(A.T)
        self._b = np.asarray(b, float).reshape(-1)

    def _r(self, Z):
        return Z @ self._AT + self._b


def _smooth_abs(r: np.ndarray, delta: float):
    """|r| and its derivative, or with ``delta > 0`` sqrt(r^2 + delta^2) - delta (within
    ``delta`` of |r|, smooth at 0)."""
    if delta > 0:
        root = np.sqrt(r * r + delta * delta)
        return root - delta, r / root
    return np.abs(r), np.sign(r)


class _L2NormCostKernel(_AffineResidualKernel):
    """‖Az+b‖; gradient Aᵀr/‖r‖, subgradient 0 at r == 0. With ``smoothing`` delta > 0:
    sqrt(‖r‖² + delta²) - delta."""

    kind = "l2norm"

    def __init__(self, ev: L2NormCost):
        super().__init__(ev.GetDenseA(), ev.b(), 1)

    def __call__(self, Z, gradients=True):
        r = self._r(Z)
        sq = np.einsum("ij,ij->i", r, r)
        delta = self.smoothing
        nr = np.sqrt(sq + delta * delta)
        vals = (nr - delta)[:, None]
        if not gradients:
            return vals, None
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(nr[:, None] > 0, r / nr[:, None], 0.0)
        return vals, (u @ self._A)[:, None, :]


class _L1NormCostKernel(_AffineResidualKernel):
    """Σ|r_i|; subgradient Aᵀ sign(r) with sign(0) = 0."""

    kind = "l1norm"

    def __init__(self, ev: L1NormCost):
        super().__init__(ev.A(), ev.b(), 1)

    def __call__(self, Z, gradients=True):
        a, da = _smooth_abs(self._r(Z), self.smoothing)
        vals = a.sum(axis=1)[:, None]
        if not gradients:
            return vals, None
        return vals, (da @ self._A)[:, None, :]


class _LInfNormCostKernel(_AffineResidualKernel):
    """max|r_i|; subgradient sign(r_j) A_j at the first maximiser j."""

    kind = "linfnorm"

    def __init__(self, ev: LInfNormCost):
        super().__init__(ev.A(), ev.b(), 1)

    def __call__(self, Z, gradients=True):
        r = self._r(Z)
        delta = self.smoothing
        if delta > 0:
            # delta log sum_i exp(|r_i|_delta / delta): within delta log m of the max.
            a, da = _smooth_abs(r, delta)
            top = a.max(axis=1, keepdims=True)
            w = np.exp((a - top) / delta)
            total = w.sum(axis=1, keepdims=True)
            vals = top + delta * np.log(total)
            if not gradients:
                return vals, None
            return vals, (((w / total) * da) @ self._A)[:, None, :]
        ar = np.abs(r)
        j = np.argmax(ar, axis=1)
        rows = np.arange(Z.shape[0])
        vals = ar[rows, j][:, None]
        if not gradients:
            return vals, None
        J = np.sign(r[rows, j])[:, None] * self._A[j]
        return vals, J[:, None, :]


class _PerspectiveQuadraticCostKernel(_AffineResidualKernel):
    """(r_1² + ... + r_m²) / r_0 with r = Az + b (Drake's PerspectiveQuadraticCost)."""

    kind = "perspective_quadratic"

    def __init__(self, ev: PerspectiveQuadraticCost):
        super().__init__(ev.A(), ev.b(), 1)

    def __call__(self, Z, gradients=True):
        r = self._r(Z)
        r0 = r[:, 0]
        s = np.einsum("ij,ij->i", r[:, 1:], r[:, 1:])
        vals = (s / r0)[:, None]
        if not gradients:
            return vals, None
        dr = np.empty_like(r)
        dr[:, 0] = -s / r0 ** 2
        dr[:, 1:] = 2.0 * r[:, 1:] / r0[:, None]
        return vals, (dr @ self._A)[:, None, :]


class _LinearConstraintKernel(BindingKernel):
    kind = "linear"
    constant_jacobian = True

    def __init__(self, ev: LinearConstraint):
        A = _dense(ev.GetDenseA())
        super().__init__(A.shape[1], A.shape[0])
        self._A = A
        self._AT = np.ascontiguousarray(A.T)

    def __call__(self, Z, gradients=True):
        n = Z.shape[0]
        vals = Z @ self._AT
        J = np.broadcast_to(self._A, (n,) + self._A.shape) if gradients else None
        return vals, J


class _QuadraticConstraintKernel(BindingKernel):
    kind = "quadratic"

    def __init__(self, ev: QuadraticConstraint):
        Q = np.asarray(ev.Q(), float)
        super().__init__(Q.shape[0], 1)
        self._Q = 0.5 * (Q + Q.T)
        self._b = np.asarray(ev.b(), float).reshape(-1)

    def __call__(self, Z, gradients=True):
        QZ = Z @ self._Q
        vals = (0.5 * np.einsum("ij,ij->i", QZ, Z) + Z @ self._b)[:, None]
        J = (QZ + self._b)[:, None, :] if gradients else None
        return vals, J


class _LorentzConeKernel(_AffineResidualKernel):
    """Drake's LorentzConeConstraint output, r = Az + b.

    kConvex / kConvexSmooth: one output ``r0 - ‖r_{1:}‖`` in [0, inf) (subgradient of the
    norm 0 at the tip). kNonconvex: two outputs ``[r0, r0² - ‖r_{1:}‖²]`` in [0, inf).
    With ``smoothing`` delta > 0 the convex form's norm is ``sqrt(‖r_{1:}‖² + delta²) -
    delta``: no kink on the cone's axis, and a set that contains the exact cone (the solver
    smooths only while particles move; restoration and the verdict see the exact cone).
    """

    kind = "lorentz_cone"

    def __init__(self, ev: LorentzConeConstraint):
        self._nonconvex = ev.eval_type() == LorentzConeConstraint.EvalType.kNonconvex
        super().__init__(ev.A(), ev.b(), 2 if self._nonconvex else 1)

    def __call__(self, Z, gradients=True):
        r = self._r(Z)
        r0, rt = r[:, 0], r[:, 1:]
        sq = np.einsum("ij,ij->i", rt, rt)
        if self._nonconvex:
            vals = np.stack([r0, r0 * r0 - sq], axis=1)
            if not gradients:
                return vals, None
            dr = np.zeros((r.shape[0], 2, r.shape[1]))
            dr[:, 0, 0] = 1.0
            dr[:, 1, 0] = 2.0 * r0
            dr[:, 1, 1:] = -2.0 * rt
            return vals, dr @ self._A
        delta = self.smoothing
        root = np.sqrt(sq + delta * delta)
        vals = (r0 - (root - delta))[:, None]
        if not gradients:
            return vals, None
        dr = np.empty_like(r)
        dr[:, 0] = 1.0
        with np.errstate(divide="ignore", invalid="ignore"):
            dr[:, 1:] = np.where(root[:, None] > 0, -rt / root[:, None], 0.0)
        return vals, (dr @ self._A)[:, None, :]


class _RotatedLorentzConeKernel(_AffineResidualKernel):
    """Drake's RotatedLorentzConeConstraint: ``[r0, r1, r0 r1 - ‖r_{2:}‖²]`` in [0, inf)."""

    kind = "rotated_lorentz_cone"

    def __init__(self, ev: RotatedLorentzConeConstraint):
        super().__init__(ev.A(), ev.b(), 3)

    def __call__(self, Z, gradients=True):
        r = self._r(Z)
        r0, r1, rt = r[:, 0], r[:, 1], r[:, 2:]
        vals = np.stack([r0, r1, r0 * r1 - np.einsum("ij,ij->i", rt, rt)], axis=1)
        if not gradients:
            return vals, None
        dr = np.zeros((r.shape[0], 3, r.shape[1]))
        dr[:, 0, 0] = 1.0
        dr[:, 1, 1] = 1.0
        dr[:, 2, 0] = r1
        dr[:, 2, 1] = r0
        dr[:, 2, 2:] = -2.0 * rt
        return vals, dr @ self._A


class _ExponentialConeKernel(_AffineResidualKernel):
    """Drake's ExponentialConeConstraint, z = Az + b: ``[z0 - z1 exp(z2 / z1), z1]`` >= 0.

    With t = z2 / z1 the Jacobian rows in z are ``[1, exp(t) (t - 1), -exp(t)]`` and
    ``[0, 1, 0]``. Where z1 == 0 the first output is not defined (NaN/inf, as in Drake);
    the adapter reports it naming the binding.
    """

    kind = "exponential_cone"

    def __init__(self, ev: ExponentialConeConstraint):
        super().__init__(ev.A(), ev.b(), 2)

    def __call__(self, Z, gradients=True):
        r = self._r(Z)
        z0, z1, z2 = r[:, 0], r[:, 1], r[:, 2]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t = z2 / z1
            e = np.exp(t)
            vals = np.stack([z0 - z1 * e, z1], axis=1)
            if not gradients:
                return vals, None
            dr = np.zeros((r.shape[0], 2, 3))
            dr[:, 0, 0] = 1.0
            dr[:, 0, 1] = e * (t - 1.0)
            dr[:, 0, 2] = -e
            dr[:, 1, 1] = 1.0
            return vals, dr @ self._A


class _ExpressionKernel(BindingKernel):
    """Symbolic expressions compiled once into vectorised numpy via SymPy.

    Values and the Jacobian (SymPy ``diff``) are lambdified with common-subexpression
    elimination. Entries that are constants are stored once and broadcast to (n,), because
    ``lambdify`` returns plain scalars for them.
    """

    kind = "expression"

    def __init__(self, expressions: Sequence, variables: Sequence):
        import sympy
        from pydrake.symbolic import to_sympy

        k, m = len(variables), len(expressions)
        super().__init__(k, m)
        syms = [sympy.Symbol(f"z{j}", real=True) for j in range(k)]
        memo = {v.get_id(): s for v, s in zip(variables, syms)}
        if len(memo) != k:
            raise ValueError("expression kernel needs distinct variables")
        exprs = [sympy.sympify(to_sympy(e, memo=memo)) for e in expressions]
        jac = [[sympy.diff(e, s) for s in syms] for e in exprs]
        self._val_const, self._val_pos, self._val_fn = self._compile(exprs, syms, (m,))
        flat = [entry for row in jac for entry in row]
        self._jac_const, self._jac_pos, self._jac_fn = self._compile(flat, syms, (m * k,))
        # Both lambdified together for the gradients=True path (shared subexpressions).
        self._both_fn = None
        nv = len(self._val_pos)
        both = [exprs[i] for i in self._val_pos] + [flat[i] for i in self._jac_pos]
        if both:
            self._both_fn = sympy.lambdify(syms, both, modules="numpy", cse=True)
        self._nv = nv

    @staticmethod
    def _compile(entries, syms, shape):
        import sympy

        const = np.zeros(shape)
        pos = []
        live = []
        for i, e in enumerate(entries):
            if not e.free_symbols:
                const[i] = float(e)
            else:
                pos.append(i)
                live.append(e)
        fn = sympy.lambdify(syms, live, modules="numpy", cse=True) if live else None
        return const, np.asarray(pos, dtype=int), fn

    @staticmethod
    def _fill(out, pos, results):
        n = out.shape[0]
        for p, r in zip(pos, results):
            out[:, p] = np.broadcast_to(np.asarray(r, dtype=float), (n,))

    def __call__(self, Z, gradients=True):
        # NaN/inf (log of a negative, 1/0, ...) are reported by the adapter, naming the
        # binding; numpy's own warnings/raising would not.
        with np.errstate(all="ignore"):
            return self._call(Z, gradients)

    def _call(self, Z, gradients):
        n, k = Z.shape
        m = self.num_outputs
        cols = [Z[:, j] for j in range(k)]
        vals = np.empty((n, m))
        vals[:] = self._val_const
        if not gradients:
            if self._val_fn is not None:
                self._fill(vals, self._val_pos, self._val_fn(*cols))
            return vals, None
        J = np.empty((n, m * k))
        J[:] = self._jac_const
        if self._both_fn is not None:
            res = self._both_fn(*cols)
            self._fill(vals, self._val_pos, res[: self._nv])
            self._fill(J, self._jac_pos, res[self._nv:])
        return vals, J.reshape(n, m, k)


_SYMBOLIC_NAN = "NaN is detected during Symbolic computation"


def _monomials(k: int, degree: int) -> np.ndarray:
    """Exponents (q, k) of every monomial in k variables of total degree at most ``degree``."""
    grids = np.stack(np.meshgrid(*[np.arange(degree + 1)] * k, indexing="ij"), axis=-1)
    E = grids.reshape(-1, k)
    E = E[E.sum(axis=1) <= degree]
    return E[np.lexsort(np.c_[E[:, ::-1], E.sum(axis=1)].T)]


class _PolynomialKernel(BindingKernel):
    """A Drake PolynomialCost / PolynomialConstraint as monomials: ``c(z) = C^T phi(z)``
    with ``phi_j(z) = prod_v z_v^E_jv``, for all particles at once.

    :meth:`fit` recovers ``C`` from the evaluator's own double values (pydrake gives the
    evaluator no polynomial and no symbolic ``Eval``) and keeps it only if Drake's values
    and AutoDiff gradients at other points agree to 1e-9 relative.
    """

    kind = "polynomial"
    MAX_DEGREE = 6
    MAX_MONOMIALS = 400

    def __init__(self, exponents: np.ndarray, coefficients: np.ndarray):
        super().__init__(exponents.shape[1], coefficients.shape[1])
        self._E = np.asarray(exponents, dtype=int)
        self._C = np.asarray(coefficients, dtype=float)
        self._degree = int(self._E.max(initial=0))

    def _powers(self, Z: np.ndarray) -> np.ndarray:
        """(n, k, degree + 1): z_v^e."""
        P = np.empty(Z.shape + (self._degree + 1,))
        P[..., 0] = 1.0
        for e in range(1, self._degree + 1):
            P[..., e] = P[..., e - 1] * Z
        return P

    def features(self, Z: np.ndarray, gradients: bool):
        """phi (n, q) and, with ``gradients``, d phi / dz (n, q, k)."""
        n, k = Z.shape
        P = self._powers(np.asarray(Z, dtype=float))
        factors = [P[:, v][:, self._E[:, v]] for v in range(k)]      # z_v^E_jv, (n, q)
        phi = factors[0].copy()
        for f in factors[1:]:
            phi *= f
        if not gradients:
            return phi, None
        dphi = np.empty((n, self._E.shape[0], k))
        for v in range(k):
            e = self._E[:, v]
            dv = e * P[:, v][:, np.maximum(e - 1, 0)]
            for u in range(k):
                if u != v:
                    dv *= factors[u]
            dphi[:, :, v] = dv
        return phi, dphi

    def __call__(self, Z, gradients=True):
        phi, dphi = self.features(Z, gradients)
        vals = phi @ self._C
        J = np.einsum("nqk,qm->nmk", dphi, self._C) if gradients else None
        return vals, J

    @classmethod
    def fit(cls, evaluator) -> Optional["_PolynomialKernel"]:
        """The kernel of ``evaluator`` (a bare polynomial evaluator), or None when no
        polynomial of degree up to ``MAX_DEGREE`` reproduces it."""
        k, m = int(evaluator.num_vars()), int(evaluator.num_outputs())
        if k == 0:
            return None
        rng = np.random.default_rng(20240613)
        for degree in range(1, cls.MAX_DEGREE + 1):
            E = _monomials(k, degree)
            if E.shape[0] > cls.MAX_MONOMIALS:
                return None
            Z = rng.uniform(-1.5, 1.5, size=(2 * E.shape[0] + 4, k))
            try:
                V = np.array([np.asarray(evaluator.Eval(z), float).reshape(m) for z in Z])
            except Exception:  # noqa: BLE001  not evaluable there: the generic path decides
                return None
            if not np.all(np.isfinite(V)):
                return None
            Phi, _ = cls(E, np.zeros((E.shape[0], m))).features(Z, False)
            C = np.linalg.lstsq(Phi, V, rcond=None)[0]
            if np.max(np.abs(Phi @ C - V)) > 1e-10 * (1.0 + np.max(np.abs(V))):
                continue
            # The monomials the fit uses (the others' coefficients are rounding noise),
            # refitted alone: fewer terms, and coefficients at the rounding of the values.
            support = np.any(np.abs(C) > 1e-11 * max(np.max(np.abs(C)), 1e-300), axis=1)
            E, Phi = E[support], Phi[:, support]
            C = np.linalg.lstsq(Phi, V, rcond=None)[0]
            kernel = cls(E, C)
            return kernel if kernel._agrees(evaluator, rng) else None
        return None

    def _agrees(self, evaluator, rng) -> bool:
        """Drake's values and AutoDiff gradients at fresh points, wider than the fit's."""
        k, m = self.num_vars, self.num_outputs
        Z = rng.uniform(-4.0, 4.0, size=(6, k))
        vals, J = self(Z, True)
        for z, v, j in zip(Z, vals, J):
            y = np.asarray(evaluator.Eval(InitializeAutoDiff(z.reshape(k, 1),
                                                             np.eye(k)))).reshape(m)
            value, grad = np.asarray(ExtractValue(y), float).reshape(m), ExtractGradient(y)
            if grad.shape != (m, k):
                return False
            scale = 1.0 + np.max(np.abs(value))
            if (np.max(np.abs(v - value)) > 1e-9 * scale
                    or np.max(np.abs(j - grad)) > 1e-9 * (1.0 + np.max(np.abs(grad)))):
                return False
        return True


_POLYNOMIAL_NAMES = ("PolynomialCost", "PolynomialConstraint")


class _GenericKernel(BindingKernel):
    """Per-particle ``evaluator.Eval`` (AutoDiffXd for gradients, doubles otherwise).

    All particles' AutoDiff inputs are created with one ``InitializeAutoDiff`` call and all
    outputs are extracted with one ``ExtractValue``/``ExtractGradient`` call, so the Python
    loop contains nothing but the ``Eval`` calls; :func:`evaluate_generic_group` does the
    same across bindings of one shape.
    """

    kind = "generic"
    gradients_with_values = True

    def __init__(self, evaluator, name: str = ""):
        super().__init__(evaluator.num_vars(), evaluator.num_outputs())
        self._eval = evaluator.Eval
        self.name = name or type(evaluator).__name__

    def __call__(self, Z, gradients=True):
        n, k = Z.shape
        m = self.num_outputs
        if n == 0:
            return np.zeros((0, m)), (np.zeros((0, m, k)) if gradients else None)
        if not gradients:
            E = self._eval
            # Rows of a C-ordered array: pybind11 copies a strided row (the column gather
            # X[:, idx] is Fortran-ordered) at twice the cost of the Eval itself.
            Z = np.ascontiguousarray(Z)
            vals = np.array([self._call(E, z, p) for p, z in enumerate(Z)],
                            dtype=float).reshape(n, m)
            return vals, None
        return evaluate_generic_group([self], [Z])[0]

    def _autodiff_outputs(self, Z: np.ndarray, Ad) -> list:
        E = self._eval
        outs = []
        for p, a in enumerate(Ad):
            try:
                outs.append(E(a))
            except Exception as exc:  # noqa: BLE001  re-raised naming the binding
                if not (isinstance(exc, RuntimeError) and _SYMBOLIC_NAN in str(exc)):
                    raise self._error(p, exc) from exc
                outs.append(self._one_sided(E, Z[p], p))
        return outs

    def _error(self, p: int, exc: Exception) -> Exception:
        """The evaluator's exception, of the same type where it can be built, naming the
        binding and the particle."""
        text = (f"binding {self.name} ({self.kind} path) raised at particle {p}: "
                f"{type(exc).__name__}: {exc}")
        try:
            return type(exc)(text)
        except Exception:  # noqa: BLE001  an exception type with another signature
            return RuntimeError(text)

    def _call(self, E, z, p: int):
        try:
            return E(z)
        except Exception as exc:  # noqa: BLE001  re-raised naming the binding
            raise self._error(p, exc) from exc

    def _one_sided(self, E, z: np.ndarray, p: int):
        """Drake's value at ``z`` with the AutoDiff gradient at ``z`` nudged off a kink.

        The direction has distinct entries, so a kink of the form |z_i - z_j| is left too.
        """
        k = z.size
        direction = 1.0 + 0.6180339887498949 * np.arange(k)
        nudged = z + 1e-9 * (1.0 + np.abs(z)) * direction
        value = np.asarray(self._call(E, z, p), float).reshape(-1)
        try:
            y = np.asarray(E(InitializeAutoDiff(nudged.reshape(k, 1), np.eye(k))))
        except RuntimeError as exc:
            raise self._error(p, exc) from exc
        grad = ExtractGradient(y.reshape(-1))
        return InitializeAutoDiff(value.reshape(-1, 1), grad).reshape(-1)


def evaluate_generic_group(kernels, Zs) -> list:
    """``[k(Z, gradients=True) for k, Z in zip(kernels, Zs)]`` for generic kernels with one
    number of variables: one ``InitializeAutoDiff`` over all their particles (kernels given
    the same ``Z`` object share its rows: bindings on the same variables) and one
    ``ExtractValue``/``ExtractGradient`` over all their outputs (pydrake's per-call cost of
    those is most of their time on a few particles), the ``Eval`` calls as before."""
    k = kernels[0].num_vars
    slot: dict = {}
    unique = []
    for Z in Zs:
        if id(Z) not in slot:
            slot[id(Z)] = sum(U.shape[0] for U in unique)
            unique.append(Z)
    total = sum(U.shape[0] for U in unique)
    Z_all = np.concatenate(unique, axis=0) if len(unique) > 1 else unique[0]
    # InitializeAutoDiff(value, gradient) reads value in column-major order: entry j is
    # Z[j % total, j // total], so its gradient row is e_{j // total}.
    Ad = InitializeAutoDiff(Z_all, np.repeat(np.eye(k), total, axis=0))
    results = [None] * len(kernels)
    autodiff, flat = [], []
    for i, (kernel, Z) in enumerate(zip(kernels, Zs)):
        size, m = Z.shape[0], kernel.num_outputs
        first = slot[id(Z)]
        part = np.array(kernel._autodiff_outputs(Z, Ad[first:first + size]))
        if part.dtype != object:
            # An evaluator that returned plain floats: zero derivatives.
            results[i] = (np.asarray(part, float).reshape(size, m), np.zeros((size, m, k)))
        else:
            autodiff.append(i)
            flat.append(part.reshape(-1))      # particle-major, then output
    if autodiff:
        Y = np.concatenate(flat) if len(flat) > 1 else flat[0]
        vals = np.asarray(ExtractValue(Y), float).reshape(-1)
        G = ExtractGradient(Y)
        if G.shape[1] == 0:
            G = np.zeros((Y.size, k))
        elif G.shape[1] != k:
            raise ValueError(
                f"evaluator returned AutoDiff outputs with {G.shape[1]} derivatives; "
                f"expected {k} (one per bound variable)")
        offset = 0
        for i in autodiff:
            size, m = Zs[i].shape[0], kernels[i].num_outputs
            stop = offset + size * m
            results[i] = (vals[offset:stop].reshape(size, m),
                          G[offset:stop].reshape(size, m, k))
            offset = stop
    return results


def evaluate_generic_batch(kernels: Sequence["_GenericKernel"], Z: np.ndarray,
                           gradients: bool) -> Optional[KernelOutput]:
    """Every generic kernel at every particle, in one pass: ``Z`` (n, B, k) holds binding
    b's variables at particle p in ``Z[p, b]``.

    Returns ``(values (n, M), jacobian (n, M, k) or None)`` with ``M`` the kernels' outputs
    side by side (kernel b's at ``M_b = sum of the outputs before it``), or None when an
    evaluator returned something else than one AutoDiff (or float) vector per call (then
    :func:`evaluate_generic_group` handles them one by one).

    Why: a trajectory program has one such binding per knot, so each evaluation is n x B
    ``Eval`` calls of a few variables each. The rows are taken from the particles by one
    gather, their AutoDiff inputs made by one ``InitializeAutoDiff``, the calls made in one
    ``map`` over the rows and every output extracted by one ``ExtractValue`` /
    ``ExtractGradient``: pydrake's per-call costs of those are most of the time of a call
    on a few variables. The values and derivatives are those of the calls one by one
    (the same ``Eval`` on the same inputs). A call that raises is redone kernel by kernel,
    so the error names the binding and the particle as :class:`_GenericKernel` does.
    """
    n, B, k = Z.shape
    evals = [kernel._eval for kernel in kernels]
    rows = np.ascontiguousarray(Z).reshape(n * B, k)
    sizes = np.array([kernel.num_outputs for kernel in kernels])
    total = int(sizes.sum())
    if n == 0:
        return np.zeros((0, total)), (np.zeros((0, total, k)) if gradients else None)
    try:
        if gradients:
            # InitializeAutoDiff(value, gradient) reads value in column-major order: entry
            # j is rows[j % (n B), j // (n B)], so its gradient row is e_{j // (n B)}.
            inputs = InitializeAutoDiff(rows, np.repeat(np.eye(k), n * B, axis=0))
        else:
            inputs = rows
        outs = list(map(_call_one, itertools.cycle(evals), inputs))
    except Exception:  # noqa: BLE001  redone one kernel at a time: the error names it
        outs = _outputs_by_kernel(kernels, Z, gradients)
    lengths = np.fromiter(map(len, outs), dtype=int, count=len(outs))
    if not np.array_equal(lengths, np.tile(sizes, n)):
        return None
    try:
        Y = np.concatenate(outs) if outs else np.zeros(0)
    except ValueError:              # outputs that are not vectors
        return None
    if Y.ndim != 1:
        return None
    if not gradients:
        if Y.dtype == object:
            return None
        return np.asarray(Y, float).reshape(n, total), None
    if Y.dtype != object:
        return None
    try:
        values = np.asarray(ExtractValue(Y), float).reshape(n, total)
        G = ExtractGradient(Y)
    except (TypeError, RuntimeError, ValueError):   # floats among the AutoDiff outputs
        return None
    if G.shape[1] == 0:
        G = np.zeros((Y.size, k))
    elif G.shape[1] != k:
        raise ValueError(f"evaluator returned AutoDiff outputs with {G.shape[1]} derivatives; "
                         f"expected {k} (one per bound variable)")
    return values, G.reshape(n, total, k)


def _call_one(E, z):
    return E(z)


def _outputs_by_kernel(kernels, Z: np.ndarray, gradients: bool) -> list:
    """The outputs of :func:`evaluate_generic_batch`'s calls, made kernel by kernel with
    each kernel's own handling (a kink's one-sided gradient, errors naming the binding and
    the particle), in the batch's particle-major order."""
    n, B, k = Z.shape
    per_kernel = []
    for b, kernel in enumerate(kernels):
        Zb = np.ascontiguousarray(Z[:, b])
        if gradients:
            Ad = InitializeAutoDiff(Zb, np.repeat(np.eye(k), n, axis=0))
            per_kernel.append([np.asarray(o) for o in kernel._autodiff_outputs(Zb, Ad)])
        else:
            E = kernel._eval
            per_kernel.append([np.asarray(kernel._call(E, z, p))
                               for p, z in enumerate(Zb)])
    return [per_kernel[b][p] for p in range(n) for b in range(B)]


# --------------------------------------------------------------------------------------
# Vectorised user evaluators
# --------------------------------------------------------------------------------------
@dataclass
class _VectorizedEntry:
    evaluator: object  # strong reference: keeps the pybind11 wrapper (and its id) alive
    batch_func: Callable
    num_vars: int
    num_outputs: int
    is_cost: bool


_REGISTRY: dict = {}


def _is_cost_evaluator(ev) -> bool:
    from pydrake.solvers import Constraint, Cost

    if isinstance(ev, Cost):
        return True
    if isinstance(ev, Constraint):
        return False
    raise TypeError(f"expected a Binding[Cost] or Binding[Constraint]; got evaluator of type "
                    f"{type(ev).__name__}")


def attach_vectorized_evaluator(binding, batch_func: Callable) -> None:
    """Tell the adapter to evaluate ``binding`` with ``batch_func`` instead of per particle.

    Parameters
    ----------
    binding : Binding[Cost] or Binding[Constraint]
        A binding already added to a program. Its evaluator's outputs must be what
        ``batch_func`` computes (the adapter trusts it; Drake's solvers keep using the
        evaluator itself).
    batch_func : callable
        ``Z (n, k) -> (values (n, m), jacobian (n, m, k))``; costs may return (n,), (n, k).
    """
    if not callable(batch_func):
        raise TypeError(f"batch_func must be callable; got {type(batch_func).__name__}")
    ev = binding.evaluator()
    is_cost = _is_cost_evaluator(ev)
    k = len(binding.variables())
    if k != ev.num_vars():
        raise ValueError(f"binding {binding_label(binding)} has {k} variables but its "
                         f"evaluator expects {ev.num_vars()}")
    _REGISTRY[id(ev)] = _VectorizedEntry(ev, batch_func, k, int(ev.num_outputs()), is_cost)


def detach_vectorized_evaluator(binding) -> None:
    """Forget a ``batch_func`` attached to ``binding`` (releases the strong reference)."""
    ev = binding.evaluator()
    entry = _REGISTRY.get(id(ev))
    if entry is not None and entry.evaluator is ev:
        del _REGISTRY[id(ev)]


def get_vectorized_evaluator(evaluator) -> Optional[Callable]:
    """The ``batch_func`` attached to ``evaluator`` (from ``binding.evaluator()``), or None."""
    entry = _REGISTRY.get(id(evaluator))
    if entry is not None and entry.evaluator is evaluator:
        return entry.batch_func
    return None


def _check_batch_output(out, n: int, m: int, k: int, is_cost: bool, name: str):
    """Normalise ``batch_func`` output to (n, m), (n, m, k) or raise naming the binding."""
    if not (isinstance(out, (tuple, list)) and len(out) == 2):
        raise ValueError(f"batch_func of {name} must return a tuple (values, jacobian); "
                         f"received {type(out).__name__}")
    vals = np.asarray(out[0], dtype=float)
    jac = np.asarray(out[1], dtype=float)
    if is_cost and vals.shape == (n,):
        vals = vals.reshape(n, 1)
    if is_cost and jac.shape == (n, k):
        jac = jac.reshape(n, 1, k)
    if vals.shape != (n, m):
        extra = f" or ({n},)" if is_cost else ""
        raise ValueError(f"batch_func of {name} returned values of shape {vals.shape}; "
                         f"expected ({n}, {m}){extra}")
    if jac.shape != (n, m, k):
        extra = f" or ({n}, {k})" if is_cost else ""
        raise ValueError(f"batch_func of {name} returned a jacobian of shape {jac.shape}; "
                         f"expected ({n}, {m}, {k}){extra}")
    return vals, jac


class _VectorizedKernel(BindingKernel):
    kind = "vectorized"
    gradients_with_values = True

    def __init__(self, batch_func: Callable, num_vars: int, num_outputs: int, is_cost: bool,
                 name: str):
        super().__init__(num_vars, num_outputs)
        self._f = batch_func
        self._is_cost = is_cost
        self._name = name

    def __call__(self, Z, gradients=True):
        n = Z.shape[0]
        out = self._f(np.array(Z, dtype=float))  # a private copy: user code may write to it
        vals, jac = _check_batch_output(out, n, self.num_outputs, self.num_vars,
                                        self._is_cost, self._name)
        return vals, (jac if gradients else None)


def _point_func_from_batch(batch_func: Callable, k: int, m: int, is_cost: bool,
                           name: str) -> Callable:
    """Per-point function for Drake (floats or AutoDiffXd) built from ``batch_func``."""

    def func(z):
        z = np.asarray(z)
        if z.dtype == object:
            v = np.asarray(ExtractValue(z), float).reshape(1, k)
            dz = ExtractGradient(z)  # (k, p)
            vals, jac = _check_batch_output(batch_func(v), 1, m, k, is_cost, name)
            out = InitializeAutoDiff(vals[0].reshape(m, 1), jac[0] @ dz).reshape(m)
            return out[0] if is_cost else out
        vals, _ = _check_batch_output(batch_func(np.asarray(z, float).reshape(1, k)), 1, m,
                                      k, is_cost, name)
        return float(vals[0, 0]) if is_cost else vals[0].copy()

    return func


def _as_var_array(vars) -> np.ndarray:
    arr = np.asarray(vars, dtype=object).reshape(-1)
    return arr


def AddVectorizedCost(prog: MathematicalProgram, batch_func: Callable, vars,
                      func: Optional[Callable] = None, description: str = ""):
    """Add a cost Drake evaluates per point and drake_svgd evaluates in batches.

    Parameters
    ----------
    prog : MathematicalProgram
    batch_func : callable
        ``Z (n, k) -> (values (n,) or (n, 1), gradient (n, k) or (n, 1, k))``.
    vars : sequence of Variable
        The ``k`` variables, in the column order of ``Z``.
    func : callable, optional
        Per-point function for Drake's solvers (float and AutoDiffXd arrays). Built from
        ``batch_func`` (chain rule on AutoDiff input) when omitted.
    description : str

    Returns
    -------
    Binding[Cost]
    """
    v = _as_var_array(vars)
    k = v.size
    name = f"vectorized cost '{description}'"
    if func is None:
        func = _point_func_from_batch(batch_func, k, 1, True, name)
    binding = prog.AddCost(func, vars=v, description=description)
    attach_vectorized_evaluator(binding, batch_func)
    return binding


def AddVectorizedConstraint(prog: MathematicalProgram, batch_func: Callable, lb, ub, vars,
                            func: Optional[Callable] = None, description: str = ""):
    """Add a constraint ``lb <= c(z) <= ub`` evaluated in batches by drake_svgd.

    Parameters
    ----------
    prog : MathematicalProgram
    batch_func : callable
        ``Z (n, k) -> (values (n, m), jacobian (n, m, k))``.
    lb, ub : array_like (m,)
    vars : sequence of Variable
        The ``k`` variables, in the column order of ``Z``.
    func : callable, optional
        Per-point function for Drake's solvers; built from ``batch_func`` when omitted.
    description : str

    Returns
    -------
    Binding[Constraint]
    """
    lb = np.asarray(lb, dtype=float).reshape(-1)
    ub = np.asarray(ub, dtype=float).reshape(-1)
    if lb.shape != ub.shape:
        raise ValueError(f"AddVectorizedConstraint '{description}': lb has shape {lb.shape} "
                         f"but ub has shape {ub.shape}; expected the same (m,)")
    v = _as_var_array(vars)
    k, m = v.size, lb.size
    name = f"vectorized constraint '{description}'"
    if func is None:
        func = _point_func_from_batch(batch_func, k, m, False, name)
    binding = prog.AddConstraint(func, lb=lb, ub=ub, vars=v, description=description)
    attach_vectorized_evaluator(binding, batch_func)
    return binding


# --------------------------------------------------------------------------------------
# Dispatch
# --------------------------------------------------------------------------------------
_COST_KERNELS = (
    (LinearCost, _LinearCostKernel),
    (QuadraticCost, _QuadraticCostKernel),
    (L2NormCost, _L2NormCostKernel),
    (L1NormCost, _L1NormCostKernel),
    (LInfNormCost, _LInfNormCostKernel),
    (PerspectiveQuadraticCost, _PerspectiveQuadraticCostKernel),
)
_CONSTRAINT_KERNELS = (
    (LinearConstraint, _LinearConstraintKernel),  # includes LinearEqualityConstraint
    (QuadraticConstraint, _QuadraticConstraintKernel),
    (LorentzConeConstraint, _LorentzConeKernel),
    (RotatedLorentzConeConstraint, _RotatedLorentzConeKernel),
    (ExponentialConeConstraint, _ExponentialConeKernel),
)


def _expression_kernel(ev, exprs) -> Optional[BindingKernel]:
    """Compile an Expression{Cost,Constraint}; None if SymPy cannot take it or disagrees
    with Drake at a probe point (then the generic path is used)."""
    try:
        kern = _ExpressionKernel(list(exprs), list(ev.vars()))
    except Exception:  # noqa: BLE001  unsupported symbolic function etc.: use generic path
        return None
    probe = np.linspace(0.3, 0.7, kern.num_vars).reshape(1, -1) if kern.num_vars else \
        np.zeros((1, 0))
    try:
        ref = np.asarray(ev.Eval(probe[0]), float).reshape(-1)
        with np.errstate(all="ignore"):
            got, _ = kern(probe, gradients=False)
    except Exception:  # noqa: BLE001
        return None
    ok = np.isfinite(ref)
    if not np.allclose(got[0][ok], ref[ok], rtol=1e-9, atol=1e-9):
        return None
    return kern


def make_kernel(binding, name: Optional[str] = None) -> BindingKernel:
    """Pick the fastest correct kernel for ``binding``.

    Order: an attached ``batch_func``; a closed-form fast path for the evaluator's type;
    a SymPy-compiled Expression{Cost,Constraint}; a Drake polynomial evaluator's recovered
    monomials; the generic per-particle AutoDiff loop.
    BoundingBoxConstraint is not a kernel: the program adapter turns it into the box.
    """
    ev = binding.evaluator()
    name = name or binding_label(binding)
    if isinstance(ev, BoundingBoxConstraint):
        raise ValueError(f"{name}: BoundingBoxConstraint belongs in the box, not a kernel")
    entry = _REGISTRY.get(id(ev))
    if entry is not None and entry.evaluator is ev:
        return _VectorizedKernel(entry.batch_func, entry.num_vars, entry.num_outputs,
                                 entry.is_cost, name)
    table = _COST_KERNELS if _is_cost_evaluator(ev) else _CONSTRAINT_KERNELS
    for cls, kernel_cls in table:
        if isinstance(ev, cls):
            return kernel_cls(ev)
    if isinstance(ev, ExpressionCost):
        kern = _expression_kernel(ev, [ev.expression()])
        if kern is not None:
            return kern
    elif isinstance(ev, ExpressionConstraint):
        kern = _expression_kernel(ev, list(np.asarray(ev.expressions()).reshape(-1)))
        if kern is not None:
            return kern
    elif type(ev) in (Cost, Constraint) and str(binding).startswith(_POLYNOMIAL_NAMES):
        kern = _PolynomialKernel.fit(ev)
        if kern is not None:
            return kern
    return _GenericKernel(ev, name)
