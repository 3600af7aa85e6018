"""Drake adapter: a :class:`~drake_svgd.stein.problem.BatchedProblem` read from a
``MathematicalProgram``.

This is the only module that reads a program. Every cost and constraint comes from
``prog.GetAllCosts()`` / ``prog.GetAllConstraints()``; nothing is restated by the user. Each
binding's variables are mapped to the program's decision-variable order with
``prog.FindDecisionVariableIndices`` (a variable listed twice in a binding gets the sum of
both derivative columns).

Sign convention (see :mod:`drake_svgd.stein.problem`)
-----------------------------------------------------
A Drake constraint row ``lb <= c(x) <= ub`` becomes

* an **equality** row ``h = c - lb`` (satisfied at ``h == 0``) when ``lb == ub`` exactly;
* otherwise one **inequality** row per finite side, satisfied at ``g <= 0``:
  ``g = c - ub`` (name suffix ``upper``) and ``g = lb - c`` (suffix ``lower``);
* no row at all when both sides are infinite.

Within a binding the upper rows come first, then the lower rows. ``BoundingBoxConstraint``
bindings are not rows: they are intersected into the box ``lower <= x <= upper`` (equal
bounds stay in the box).

Costs are summed: ``cost = Σ_b c_b(x)``; the target density is the Stein core's business.

Evaluation paths per binding are chosen by :func:`drake_svgd.evaluators.make_kernel`: an
attached ``batch_func``, closed-form numpy for Linear/Quadratic/L1/L2/LInf/Perspective costs
and Linear/LinearEquality/Quadratic/(Rotated)LorentzCone/ExponentialCone constraints,
SymPy-compiled
Expression costs/constraints, and a per-particle AutoDiff loop for everything else.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np
from pydrake.solvers import (
    BoundingBoxConstraint,
    LinearComplementarityConstraint,
    LinearMatrixInequalityConstraint,
    MathematicalProgram,
    PositiveSemidefiniteConstraint,
)
from pydrake.symbolic import Variable

from drake_svgd.evaluators import (
    BindingKernel,
    _GenericKernel,
    evaluate_generic_batch,
    evaluate_generic_group,
    make_kernel,
)
from drake_svgd.stein.problem import Evaluation

__all__ = ["ProgramAdapter"]

_UNSUPPORTED = (
    PositiveSemidefiniteConstraint,
    LinearMatrixInequalityConstraint,
    LinearComplementarityConstraint,
)

_SUPPORTED_TEXT = (
    "supported: LinearCost, QuadraticCost, L1NormCost, L2NormCost, LInfNormCost, "
    "PerspectiveQuadraticCost, ExpressionCost, LinearConstraint, LinearEqualityConstraint, "
    "BoundingBoxConstraint, QuadraticConstraint, LorentzConeConstraint, "
    "RotatedLorentzConeConstraint, ExponentialConeConstraint, ExpressionConstraint, and "
    "any other evaluator whose "
    "Eval accepts AutoDiffXd (Python functions, IK constraints, ...) via the generic path"
)


def _psd_hint(ev) -> str:
    """For a 2x2 PSD constraint: the equivalent rotated Lorentz cone, which is supported."""
    if isinstance(ev, PositiveSemidefiniteConstraint) and ev.matrix_rows() == 2:
        return ("a 2x2 PSD constraint [[a, b], [b, c]] is the rotated Lorentz cone "
                "a >= 0, c >= 0, a c >= b²: prog.AddRotatedLorentzConeConstraint([a, c, b]) "
                "states it as a supported smooth constraint; ")
    return ""


@dataclass
class _Entry:
    """One cost or constraint binding with its kernel and index maps."""

    binding: object
    name: str
    kernel: BindingKernel
    idx: np.ndarray        # (k,) program columns of the binding's variables
    ucols: np.ndarray      # (u,) distinct program columns
    merge: Optional[np.ndarray]  # (k, u) 0/1 matrix summing repeated columns; None if none
    # constraints only
    eq_sel: Optional[np.ndarray] = None
    eq_off: Optional[np.ndarray] = None
    h0: int = 0
    in_sel: Optional[np.ndarray] = None
    in_sign: Optional[np.ndarray] = None
    in_off: Optional[np.ndarray] = None
    g0: int = 0

    def local_jacobian_to_unique(self, J: np.ndarray) -> np.ndarray:
        return J if self.merge is None else J @ self.merge


def _as_slice(cols: np.ndarray):
    """``cols`` as a slice when it is a contiguous ascending range (a basic index writes
    into the (n, m, d) Jacobian in place; an index array makes numpy buffer the block)."""
    if cols.size and cols[-1] - cols[0] + 1 == cols.size and np.all(np.diff(cols) == 1):
        return slice(int(cols[0]), int(cols[-1]) + 1)
    return cols


@dataclass
class _Batch:
    """Generic bindings on ``k`` variables each, evaluated in one pass
    (:func:`~drake_svgd.evaluators.evaluate_generic_batch`) and written into the rows of
    ``h`` and ``g`` and their Jacobians by one indexed copy each, instead of one block per
    binding (a trajectory program has one binding per knot).

    ``*_src`` index the batch's values (n, M) or its flattened Jacobian (n, M k); ``*_dst``
    the rows of ``h`` / ``g`` or their flattened Jacobians (n, rows d). Costs are summed by
    the caller in binding order (the sum is then the per-binding one, bit for bit).
    """

    keys: List[tuple]                 # (is_cost, index) of each binding, in batch order
    kernels: list
    columns: np.ndarray               # (B, k) program columns of each binding's variables
    offsets: np.ndarray               # (B + 1,) each binding's first output column
    gradients: bool
    h_src: np.ndarray
    h_dst: np.ndarray
    h_off: np.ndarray
    g_src: np.ndarray
    g_dst: np.ndarray
    g_sign: np.ndarray
    g_off: np.ndarray
    Jh_src: np.ndarray
    Jh_dst: np.ndarray
    Jg_src: np.ndarray
    Jg_dst: np.ndarray
    Jg_sign: np.ndarray

    def outputs(self, values: np.ndarray, jacobian: Optional[np.ndarray]) -> dict:
        """Each binding's raw output ``(values (n, m), jacobian (n, m, k) or None)``."""
        return {key: (values[:, a:b], None if jacobian is None else jacobian[:, a:b])
                for key, a, b in zip(self.keys, self.offsets[:-1], self.offsets[1:])}


def _write_rows(e: "_Entry", vals: np.ndarray, J, wanted: bool, every: bool,
                equalities_only: bool, h: np.ndarray, g: np.ndarray, Jh, Jg) -> None:
    """One constraint binding's values (and Jacobian rows) written into ``h``/``g`` (and
    ``Jh``/``Jg``) at its offsets, lower-bound rows signed."""
    ne, ni = e.eq_sel.size, e.in_sel.size
    if wanted:
        # A constant Jacobian is one (m, k) matrix broadcast over the particles:
        # its rows are selected and signed once and broadcast into place, never
        # copied per particle.
        Ju = e.local_jacobian_to_unique(J[:1] if e.kernel.constant_jacobian else J)
        cols = _as_slice(e.ucols)
    if ne:
        h[:, e.h0:e.h0 + ne] = vals[:, e.eq_sel] + e.eq_off
        if wanted:
            Jh[:, e.h0:e.h0 + ne, cols] = Ju[:, e.eq_sel, :]
    if ni and not equalities_only:
        g[:, e.g0:e.g0 + ni] = vals[:, e.in_sel] * e.in_sign + e.in_off
        if every and isinstance(cols, slice) and Ju.shape[0] == Jg.shape[0]:
            # Rows taken straight into their block (no (n, rows, k) temporary); the
            # lower rows (sign -1) negated there, which is the same product.
            block = Jg[:, e.g0:e.g0 + ni, cols]
            np.take(Ju, e.in_sel, axis=1, out=block, mode="clip")
            num_upper = int(np.count_nonzero(e.in_sign > 0))
            np.negative(block[:, num_upper:], out=block[:, num_upper:])
        elif every:
            rows = Ju[:, e.in_sel, :]       # a copy (fancy index): sign it in place
            rows *= e.in_sign[:, None]
            Jg[:, e.g0:e.g0 + ni, cols] = rows


def _check_continuous(prog: MathematicalProgram) -> None:
    for i in range(int(prog.num_vars())):
        v = prog.decision_variable(i)
        if v.get_type() != Variable.Type.CONTINUOUS:
            raise ValueError(
                f"decision variable {v.get_name()} (index {i}) has type "
                f"{v.get_type().name}; drake_svgd samples continuous variables only "
                f"(expected {Variable.Type.CONTINUOUS.name})")


class ProgramAdapter:
    """Batched evaluation of a ``MathematicalProgram`` (implements ``BatchedProblem``).

    Parameters
    ----------
    prog : MathematicalProgram
        Read once at construction. Adding costs/constraints afterwards is not seen: build
        a new adapter.
    parallel : drake_svgd.parallel.ExecutorEvaluation, optional
        Evaluates the per-particle (generic) bindings over an executor, particles split in
        chunks; checked against ``prog`` here. Everything vectorised stays in this process.
    require_proper_target : bool
        Raise for an improper target (see Notes). False only to evaluate bindings of a
        program that is not sampled (tests, diagnostics).

    Attributes
    ----------
    num_vars : int
    lower, upper : (d,) arrays
        Box from all BoundingBoxConstraints (intersected).
    num_equalities, num_inequalities : int
    decision_variables : (d,) array of Variable
    equality_names, inequality_names : list of str
        One readable label per row, e.g. ``"QuadraticConstraint[0] 'desc' upper"``.
    cost_names : list of str
    initial_guess : (d,) array
        ``prog.GetInitialGuess``; NaN where unset.
    gradients_are_free : bool
        True when the program has per-particle bindings (a user's batch function, which
        returns its Jacobian with its values; an AutoDiff ``Eval``, whose one pass gives
        both): they dominate an evaluation, and the closed-form bindings are cheap either
        way. A line search then evaluates its trials with gradients, and the driver takes
        the accepted trial's evaluation for the next step instead of evaluating there
        again (``stein.drivers.build_step``). Set it False to evaluate trials values-only.

    Raises
    ------
    ValueError
        No decision variables; non-continuous decision variables; empty box (lower >
        upper); a finite box whose width overflows float64 (e.g. ``[-1e308, 1e308]``: use
        ``-inf``/``inf`` for an unbounded side); ``lb > ub`` rows; an improper target
        (below).
    NotImplementedError
        PSD, LMI or linear-complementarity constraints (a 2x2 PSD constraint is a rotated
        Lorentz cone; the error says how to write it).

    Notes
    -----
    Improper targets. exp(-alpha f) must be normalisable on the feasible set. A decision
    variable unbounded on some side of its box that appears in no cost and no constraint
    makes the density flat along that variable over an unbounded interval: no
    distribution exists, so the adapter raises, naming the variables. A variable that
    appears in a constraint (with or without a cost) is accepted: the constraint may bound
    it (a disk, an IK target), which the adapter cannot decide in general; without any
    cost the target is then uniform on the feasible set.
    """

    def __init__(self, prog: MathematicalProgram, parallel=None,
                 require_proper_target: bool = True):
        if not isinstance(prog, MathematicalProgram):
            raise TypeError(f"ProgramAdapter expects a MathematicalProgram; got "
                            f"{type(prog).__name__}")
        self.prog = prog
        self.decision_variables = prog.decision_variables()
        #: "raise": a non-finite value or gradient is an error naming the binding (direct
        #: use); "mark": it is left in the evaluation for the driver to handle at that
        #: particle, and counted per binding in ``nonfinite_counts`` (a run).
        self.nonfinite = "raise"
        self._visualizers = [(binding.evaluator(), prog.FindDecisionVariableIndices(
            binding.variables())) for binding in prog.visualization_callbacks()]
        self.nonfinite_counts: Dict[str, int] = {}
        d = self.num_vars = int(prog.num_vars())
        if d == 0:
            raise ValueError("the program has no decision variables, so there is nothing to "
                             "sample; add them with prog.NewContinuousVariables(...)")
        _check_continuous(prog)
        self.initial_guess = np.asarray(prog.GetInitialGuess(self.decision_variables),
                                        float).reshape(d)

        type_counts: Dict[str, int] = {}

        def label(binding) -> str:
            ev = binding.evaluator()
            t = type(ev).__name__
            i = type_counts.get(t, 0)
            type_counts[t] = i + 1
            return f"{t}[{i}] '{ev.get_description()}'"

        self._costs: List[_Entry] = []
        self.cost_names: List[str] = []
        for b in prog.GetAllCosts():
            name = label(b)
            self._costs.append(self._make_entry(b, name))
            self.cost_names.append(name)

        self.lower = np.full(d, -np.inf)
        self.upper = np.full(d, np.inf)
        self._constraints: List[_Entry] = []
        self.equality_names: List[str] = []
        self.inequality_names: List[str] = []
        self._box_bindings = []
        h0 = g0 = 0
        for b in prog.GetAllConstraints():
            ev = b.evaluator()
            name = label(b)
            if isinstance(ev, _UNSUPPORTED):
                raise NotImplementedError(
                    f"constraint {name} (evaluator {type(ev).__name__}) is not supported by "
                    f"drake_svgd's ProgramAdapter: it is not a vector c(x) with bounds "
                    f"lb <= c(x) <= ub that can be differentiated particle-wise; "
                    f"{_psd_hint(ev)}{_SUPPORTED_TEXT}")
            if isinstance(ev, BoundingBoxConstraint):
                self._add_box(b, name)
                continue
            h0, g0 = self._add_constraint(b, name, h0, g0)
        self.num_equalities = h0
        self.num_inequalities = g0
        self._check_box()
        if require_proper_target:
            self.check_proper_target()
        self.parallel = parallel
        if parallel is not None:
            parallel.attach(self)
        self._opaque = ([(True, i) for i, e in enumerate(self._costs)
                         if e.kernel.kind == "generic"]
                        + [(False, i) for i, e in enumerate(self._constraints)
                           if e.kernel.kind == "generic"])
        self.gradients_are_free = any(e.kernel.gradients_with_values
                                      for e in self._costs + self._constraints)
        self._batch_plans: Dict[tuple, List[_Batch]] = {}

    def _add_constraint(self, b, name: str, h0: int, g0: int) -> Tuple[int, int]:
        """One constraint binding: its rows split into equalities and one-sided
        inequalities, numbered from ``h0`` / ``g0``; returns the next offsets."""
        ev = b.evaluator()
        e = self._make_entry(b, name)
        lb = np.asarray(ev.lower_bound(), float).reshape(-1)
        ub = np.asarray(ev.upper_bound(), float).reshape(-1)
        m = e.kernel.num_outputs
        if lb.size != m or ub.size != m:
            raise ValueError(f"constraint {name}: bounds have {lb.size}/{ub.size} entries "
                             f"but the evaluator has {m} outputs")
        bad = np.flatnonzero((lb > ub) | np.isnan(lb) | np.isnan(ub)
                             | ((lb == ub) & ~np.isfinite(lb)))
        if bad.size:
            r = int(bad[0])
            raise ValueError(f"constraint {name} row {r}: bounds lb={lb[r]} ub={ub[r]} "
                             f"are infeasible; expected lb <= ub with lb == ub finite")
        eq = np.flatnonzero(lb == ub)
        up = np.flatnonzero((lb != ub) & np.isfinite(ub))
        lo = np.flatnonzero((lb != ub) & np.isfinite(lb))
        e.eq_sel, e.eq_off, e.h0 = eq, -lb[eq], h0
        e.in_sel = np.concatenate([up, lo])
        e.in_sign = np.concatenate([np.ones(up.size), -np.ones(lo.size)])
        e.in_off = np.concatenate([-ub[up], lb[lo]])
        e.g0 = g0
        row = (lambda r: f" row {r}") if m > 1 else (lambda r: "")
        self.equality_names += [f"{name}{row(r)}" for r in eq]
        self.inequality_names += [f"{name}{row(r)} upper" for r in up]
        self.inequality_names += [f"{name}{row(r)} lower" for r in lo]
        self._constraints.append(e)
        return h0 + eq.size, g0 + e.in_sel.size

    def _check_box(self) -> None:
        empty = np.flatnonzero(self.lower > self.upper)
        if empty.size:
            i = int(empty[0])
            raise ValueError(
                f"bounding boxes on variable {self.decision_variables[i].get_name()} "
                f"(index {i}) intersect to lower={self.lower[i]} > upper={self.upper[i]}; "
                f"expected lower <= upper (from {', '.join(self._box_bindings)})")
        with np.errstate(over="ignore", invalid="ignore"):
            overflow = np.flatnonzero(np.isfinite(self.lower) & np.isfinite(self.upper)
                                      & ~np.isfinite(self.upper - self.lower))
        if overflow.size:
            i = int(overflow[0])
            raise ValueError(
                f"the box of {self.decision_variables[i].get_name()} (index {i}) is "
                f"[{self.lower[i]:.6g}, {self.upper[i]:.6g}]: its width overflows float64; "
                f"use -inf/inf for an unbounded side (from {', '.join(self._box_bindings)})")

    def check_proper_target(self) -> None:
        """Raise for variables unbounded in the box and in no cost or constraint (see Notes)."""
        used = np.zeros(self.num_vars, dtype=bool)
        for e in self._costs + self._constraints:
            used[e.idx] = True
        free = np.flatnonzero(~used & ~(np.isfinite(self.lower) & np.isfinite(self.upper)))
        if free.size:
            names = ", ".join(self.decision_variables[i].get_name() for i in free[:10])
            more = f" and {free.size - 10} more" if free.size > 10 else ""
            raise ValueError(
                f"improper target: decision variable(s) {names}{more} are unbounded and "
                f"appear in no cost and no constraint, so exp(-alpha f) is flat along them "
                f"over an unbounded interval and has no distribution; bound them "
                f"(AddBoundingBoxConstraint) or add a cost or constraint on them")

    @property
    def linear_equalities(self) -> bool:
        """Every binding with equality rows has a constant Jacobian (the set {h = 0} is
        affine)."""
        return all(e.kernel.constant_jacobian for e in self._constraints if e.eq_sel.size)

    def constant_cost_hessian(self) -> Optional[np.ndarray]:
        """The (d, d) Hessian of the cost when every cost binding is linear or quadratic
        (then it is constant), else None."""
        H = np.zeros((self.num_vars, self.num_vars))
        for e in self._costs:
            if e.kernel.kind == "linear":
                continue
            if e.kernel.kind != "quadratic":
                return None
            np.add.at(H, (e.idx[:, None], e.idx[None, :]), e.kernel._Q)
        return H

    @property
    def cost_constant(self) -> float:
        """The sum of the constant terms of the linear and quadratic costs."""
        return float(sum(e.kernel.constant for e in self._costs))

    def include_cost_constant(self, include: bool) -> None:
        """Whether ``evaluate``'s cost carries :attr:`cost_constant` (a sampling run leaves
        it out: it does not change the target and costs the line search its resolution)."""
        for e in self._costs:
            e.kernel.include_constant = bool(include)

    def smooth_costs(self, delta: float) -> None:
        """Smooth the kinks of norm costs by ``delta`` (0: exact). A line search cannot
        pass a kink that every particle sits on (e.g. a zero-length segment of a path's
        length cost): to first order every step looks uphill there."""
        for e in self._costs:
            e.kernel.smoothing = float(delta)

    def smooth_cones(self, delta: float) -> None:
        """Smooth the axis kink of Lorentz-cone constraints by ``delta`` (0: exact). The
        smoothed cone contains the exact one, so it is for the moving particles only: a
        particle on the axis behind the tip would otherwise see every step as uphill."""
        for e in self._constraints:
            if e.kernel.kind == "lorentz_cone":
                e.kernel.smoothing = float(delta)

    def evaluate_here(self, X: np.ndarray, gradients: bool = False) -> Evaluation:
        """:meth:`evaluate` in this process, on the user's own program (no executor)."""
        parallel, self.parallel = self.parallel, None
        try:
            return self.evaluate(X, gradients)
        finally:
            self.parallel = parallel

    def visualize(self, points: np.ndarray, evaluation: Evaluation) -> None:
        """Call the program's visualization callbacks (``prog.AddVisualizationCallback``)
        with the current lowest-cost particle, as Drake's solvers do once per iteration."""
        if not self._visualizers:
            return
        best = int(np.argmin(np.where(np.isfinite(evaluation.cost), evaluation.cost, np.inf)))
        for evaluator, idx in self._visualizers:
            evaluator.Eval(points[best, idx])

    # ----------------------------------------------------------------------------------
    def _indices(self, binding) -> np.ndarray:
        return np.asarray(self.prog.FindDecisionVariableIndices(binding.variables()),
                          dtype=int).reshape(-1)

    def _make_entry(self, binding, name: str) -> _Entry:
        idx = self._indices(binding)
        kernel = make_kernel(binding, name)
        if kernel.num_vars != idx.size:
            raise ValueError(f"{name}: binding has {idx.size} variables but its evaluator "
                             f"expects {kernel.num_vars}")
        ucols, inv = np.unique(idx, return_inverse=True)
        if ucols.size == idx.size:
            return _Entry(binding, name, kernel, idx, idx, None)
        merge = np.zeros((idx.size, ucols.size))
        merge[np.arange(idx.size), inv.reshape(-1)] = 1.0
        return _Entry(binding, name, kernel, idx, ucols, merge)

    def _add_box(self, binding, name: str) -> None:
        ev = binding.evaluator()
        idx = self._indices(binding)
        lb = np.asarray(ev.lower_bound(), float).reshape(-1)
        ub = np.asarray(ev.upper_bound(), float).reshape(-1)
        np.maximum.at(self.lower, idx, lb)
        np.minimum.at(self.upper, idx, ub)
        self._box_bindings.append(name)

    def _check_X(self, X) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.num_vars:
            raise ValueError(f"X must have shape (n, {self.num_vars}) (particles x decision "
                             f"variables); received {X.shape}")
        return X

    def _eval_entry(self, e: _Entry, X: np.ndarray, gradients: bool, check: bool,
                    remote=None):
        vals, J = remote if remote is not None else e.kernel(X[:, e.idx], gradients)
        if not gradients:
            J = None
        if check:
            bad_v = ~np.isfinite(vals)
            bad_j = None if J is None or e.kernel.constant_jacobian else ~np.isfinite(J)
            if bad_v.any() or (bad_j is not None and bad_j.any()):
                if self.nonfinite == "mark":
                    rows = bad_v.any(axis=1)
                    if bad_j is not None:
                        rows |= bad_j.reshape(bad_j.shape[0], -1).any(axis=1)
                    self.nonfinite_counts[e.name] = (self.nonfinite_counts.get(e.name, 0)
                                                     + int(rows.sum()))
                    return vals, J
                if bad_v.any():
                    p, r = np.argwhere(bad_v)[0]
                    what = f"value {vals[p, r]}"
                else:
                    p, r, c = np.argwhere(bad_j)[0]
                    what = (f"derivative {J[p, r, c]} w.r.t. "
                            f"{self.decision_variables[e.idx[c]].get_name()}")
                raise FloatingPointError(
                    f"binding {e.name} (evaluator {type(e.binding.evaluator()).__name__}, "
                    f"{e.kernel.kind} path) returned a non-finite {what} at particle {p}, "
                    f"output row {r}; expected finite values and gradients")
        return vals, J

    # ----------------------------------------------------------------------------------
    def evaluate(self, X: np.ndarray, gradients: bool = True,
                 jacobians: str = "all") -> Evaluation:
        """Evaluate cost, ``h`` and ``g`` (and Jacobians) at particles ``X`` (n, d).

        ``jacobians="equalities"`` (with ``gradients``): only the equality Jacobian, the
        cost gradient and inequality Jacobian left None (a projected random-walk move needs
        the normals and the values only; the cost bindings then skip AutoDiff).

        Raises
        ------
        ValueError
            ``X`` has the wrong shape or non-finite entries.
        FloatingPointError
            A binding produced NaN/inf; the message names it and the particle.
        """
        X = self._check_X(X)
        bad = ~np.isfinite(X)
        if bad.any():
            p, j = np.argwhere(bad)[0]
            raise ValueError(f"X[{p}, {j}] (particle {p}, variable "
                             f"{self.decision_variables[j].get_name()}) is {X[p, j]}; "
                             f"expected finite particles")
        if jacobians not in ("all", "equalities"):
            raise ValueError(f"`jacobians` must be 'all' or 'equalities', got {jacobians!r}")
        return self._evaluate(X, gradients, check=True, jacobians=jacobians)

    def _wants_jacobian(self, key, gradients: bool, jacobians: str) -> bool:
        if not gradients or jacobians == "all":
            return gradients
        return self._has_equalities(key)

    def _has_equalities(self, key) -> bool:
        return not key[0] and self._constraints[key[1]].eq_sel.size > 0

    def _batches(self, gradients: bool, jacobians: str, equalities_only: bool,
                 costs: bool = True) -> List[_Batch]:
        """The generic bindings evaluated in batches in this mode (built once per mode):
        the bindings on as many variables, with and without Jacobians apart. Bindings
        listing a variable twice keep the per-binding path."""
        mode = (gradients, jacobians, equalities_only, costs)
        plans = self._batch_plans.get(mode)
        if plans is not None:
            return plans
        groups: Dict[tuple, list] = {}
        for key in self._opaque:
            if (equalities_only and not self._has_equalities(key)) or (key[0] and not costs):
                continue
            e = (self._costs if key[0] else self._constraints)[key[1]]
            if not isinstance(e.kernel, _GenericKernel) or e.merge is not None:
                continue
            wanted = self._wants_jacobian(key, gradients, jacobians)
            groups.setdefault((e.kernel.num_vars, wanted), []).append((key, e))
        d = self.num_vars
        every = gradients and jacobians == "all"
        plans = []
        for (k, wanted), members in groups.items():
            sizes = [e.kernel.num_outputs for _, e in members]
            offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
            parts = {name: [] for name in ("h_src", "h_dst", "h_off", "g_src", "g_dst",
                                           "g_sign", "g_off", "Jh_src", "Jh_dst", "Jg_src",
                                           "Jg_dst", "Jg_sign")}
            local = np.arange(k)
            for (key, e), first in zip(members, offsets[:-1]):
                if key[0]:
                    continue
                outs = first + e.eq_sel
                rows = e.h0 + np.arange(e.eq_sel.size)
                parts["h_src"].append(outs)
                parts["h_dst"].append(rows)
                parts["h_off"].append(e.eq_off)
                if wanted:
                    parts["Jh_src"].append((outs[:, None] * k + local).ravel())
                    parts["Jh_dst"].append((rows[:, None] * d + e.idx[None, :]).ravel())
                if equalities_only:
                    continue
                outs = first + e.in_sel
                rows = e.g0 + np.arange(e.in_sel.size)
                parts["g_src"].append(outs)
                parts["g_dst"].append(rows)
                parts["g_sign"].append(e.in_sign)
                parts["g_off"].append(e.in_off)
                if wanted and every:
                    parts["Jg_src"].append((outs[:, None] * k + local).ravel())
                    parts["Jg_dst"].append((rows[:, None] * d + e.idx[None, :]).ravel())
                    parts["Jg_sign"].append(np.repeat(e.in_sign, k))
            arrays = {name: (np.concatenate(v) if v else np.zeros(0)).astype(
                float if name.endswith(("off", "sign")) else int)
                for name, v in parts.items()}
            plans.append(_Batch(keys=[key for key, _ in members],
                                kernels=[e.kernel for _, e in members],
                                columns=np.array([e.idx for _, e in members]).reshape(-1, k),
                                offsets=offsets, gradients=wanted, **arrays))
        self._batch_plans[mode] = plans
        return plans

    def _run_batches(self, X: np.ndarray, gradients: bool, jacobians: str,
                     equalities_only: bool, costs: bool, check: bool, h, g, Jh, Jg):
        """Evaluate the batched generic bindings and write their constraint rows into
        ``h``, ``g``, ``Jh``, ``Jg`` (``Jh``/``Jg`` may be None). Returns the keys written
        and the raw outputs the caller still handles: every cost, and every binding of a
        batch with a non-finite output (the caller's checks name it or mark it)."""
        handled, raw = set(), {}
        n = X.shape[0]
        for batch in self._batches(gradients, jacobians, equalities_only, costs):
            out = evaluate_generic_batch(batch.kernels, X[:, batch.columns], batch.gradients)
            if out is None:
                kernels = batch.kernels
                outs = evaluate_generic_group(kernels, [X[:, c] for c in batch.columns]) \
                    if batch.gradients else [kern(X[:, c], False)
                                             for kern, c in zip(kernels, batch.columns)]
                raw.update(zip(batch.keys, outs))
                continue
            V, G = out
            if check and not (np.isfinite(V).all() and (G is None or np.isfinite(G).all())):
                raw.update(batch.outputs(V, G))
                continue
            raw.update({key: value for key, value in batch.outputs(V, G).items() if key[0]})
            handled.update(key for key in batch.keys if not key[0])
            if batch.h_dst.size:
                h[:, batch.h_dst] = V[:, batch.h_src] + batch.h_off
            if batch.g_dst.size:
                g[:, batch.g_dst] = V[:, batch.g_src] * batch.g_sign + batch.g_off
            if G is not None and n:
                flat = G.reshape(n, -1)
                if batch.Jh_dst.size:
                    Jh.reshape(n, -1)[:, batch.Jh_dst] = flat[:, batch.Jh_src]
                if batch.Jg_dst.size and Jg is not None:
                    Jg.reshape(n, -1)[:, batch.Jg_dst] = flat[:, batch.Jg_src] * batch.Jg_sign
        return handled, raw

    def _opaque_outputs(self, X: np.ndarray, gradients: bool, jacobians: str = "all",
                        equalities_only: bool = False, skip=()) -> dict:
        """Raw outputs of the generic bindings not in ``skip``, over the executor (when one
        is attached and the particles are many enough to split), else here."""
        if not self._opaque:
            return {}
        out = (self.parallel.evaluate(X, gradients)
               if self.parallel is not None and jacobians == "all" and not equalities_only
               else None)
        if out is None:
            out = {}
            groups: Dict[tuple, list] = {}
            for key in self._opaque:
                if key in skip or (equalities_only and not self._has_equalities(key)):
                    continue
                e = (self._costs if key[0] else self._constraints)[key[1]]
                wanted = self._wants_jacobian(key, gradients, jacobians)
                if not wanted:
                    out[key] = e.kernel(X[:, e.idx], False)
                elif isinstance(e.kernel, _GenericKernel):
                    # Bindings on as many variables share the AutoDiff set-up and
                    # extraction (on the same variables, the same AutoDiff rows).
                    groups.setdefault(e.kernel.num_vars, []).append((key, e))
                else:
                    out[key] = e.kernel(X[:, e.idx], True)
            columns: Dict[bytes, np.ndarray] = {}
            for members in groups.values():
                Zs = []
                for _, e in members:
                    key_ = e.idx.tobytes()
                    if key_ not in columns:
                        columns[key_] = X[:, e.idx]
                    Zs.append(columns[key_])
                results = evaluate_generic_group([e.kernel for _, e in members], Zs)
                out.update({key: r for (key, _), r in zip(members, results)})
        return out

    def _evaluate(self, X: np.ndarray, gradients: bool, check: bool,
                  jacobians: str = "all", equalities_only: bool = False,
                  costs: bool = True) -> Evaluation:
        """``equalities_only``: only the bindings with equality rows (the cost and ``g`` are
        left at 0; ``jacobians`` is then "equalities"). ``costs`` False: no cost binding
        (the cost is left at 0, its gradient None)."""
        n, d = X.shape
        mh, mg = self.num_equalities, self.num_inequalities
        cost = np.zeros(n)
        h = np.zeros((n, mh))
        g = np.zeros((n, mg))
        dcost = Jh = Jg = None
        every = gradients and jacobians == "all"
        # Constraint Jacobians that are all constant (linear bindings only) are assembled
        # once and returned broadcast over the particles (read-only, no (n, m, d) storage).
        constant = all(e.kernel.constant_jacobian for e in self._constraints)
        if gradients:
            Jh = np.zeros((1 if constant else n, mh, d))
        if every:
            dcost = np.zeros((n, d)) if costs else None
            Jg = np.zeros((1 if constant else n, mg, d))
        handled, remote = set(), {}
        if self.parallel is None:
            # Here (no executor): the batched generic bindings first, written in place.
            handled, remote = self._run_batches(X, gradients, jacobians, equalities_only,
                                                costs, check, h, g, Jh, Jg)
        skip = remote.keys() | handled
        if not costs:
            skip |= {key for key in self._opaque if key[0]}
        remote.update(self._opaque_outputs(X, gradients, jacobians, equalities_only,
                                           skip=skip))
        for i, e in enumerate(() if equalities_only or not costs else self._costs):
            vals, J = self._eval_entry(e, X, every, check, remote.get((True, i)))
            cost += vals[:, 0]
            if every:
                dcost[:, e.ucols] += e.local_jacobian_to_unique(J[:, 0, :])
        for i, e in enumerate(self._constraints):
            ne = e.eq_sel.size
            if (equalities_only and not ne) or (False, i) in handled:
                continue
            wanted = self._wants_jacobian((False, i), gradients, jacobians)
            vals, J = self._eval_entry(e, X, wanted, check, remote.get((False, i)))
            _write_rows(e, vals, J, wanted, every, equalities_only, h, g, Jh, Jg)
        if gradients and constant:
            Jh = np.broadcast_to(Jh, (n, mh, d))
            if every:
                Jg = np.broadcast_to(Jg, (n, mg, d))
        return Evaluation(cost=cost, equalities=h, inequalities=g, cost_gradient=dcost,
                          equality_jacobian=Jh, inequality_jacobian=Jg)

    def evaluate_constraints(self, X: np.ndarray, gradients: bool = True) -> Evaluation:
        """:meth:`evaluate` without the costs (the cost is 0, its gradient None): a
        restoration onto the constraint set needs the rows and their Jacobians only."""
        X = self._check_X(X)
        if not np.all(np.isfinite(X)):
            return self.evaluate(X, gradients)        # raises, naming the particle
        return self._evaluate(X, gradients, check=True, costs=False)

    def evaluate_equalities(self, X: np.ndarray, gradients: bool = False):
        """The equality residuals ``h`` (n, m_h) alone, and with ``gradients`` their Jacobian
        (n, m_h, d): only the bindings with equality rows are evaluated (a projection onto
        ``{h = 0}`` needs nothing else)."""
        E = self._evaluate(self._check_X(X), gradients, check=True, jacobians="equalities",
                           equalities_only=True)
        return (E.equalities, E.equality_jacobian) if gradients else E.equalities

    def evaluate_binding(self, binding_index: int, X: np.ndarray, gradients: bool = True,
                         cost: bool = False):
        """Raw evaluator output of one binding in program coordinates.

        Returns ``(values (n, m), jacobian (n, m, d) or None)`` for the ``binding_index``-th
        non-box constraint (or cost, with ``cost=True``), i.e. what
        ``prog.EvalBinding(binding, InitializeAutoDiff(x))`` gives per particle. Useful for
        tests and for diagnosing a single binding.
        """
        X = self._check_X(X)
        e = (self._costs if cost else self._constraints)[binding_index]
        vals, J = self._eval_entry(e, X, gradients, check=False)
        if not gradients:
            return vals, None
        full = np.zeros((X.shape[0], vals.shape[1], self.num_vars))
        full[:, :, e.ucols] = e.local_jacobian_to_unique(J)
        return vals, full

    @property
    def cost_bindings(self) -> list:
        """The cost bindings in evaluation order."""
        return [e.binding for e in self._costs]

    @property
    def constraint_bindings(self) -> list:
        """The non-box constraint bindings in evaluation order."""
        return [e.binding for e in self._constraints]

    @property
    def kernel_kinds(self) -> Dict[str, str]:
        """Which evaluation path each binding uses, by name (e.g. ``"generic"``)."""
        return {e.name: e.kernel.kind for e in self._costs + self._constraints}

    # ----------------------------------------------------------------------------------
    def check_satisfied(self, X: np.ndarray, tol: float = 1e-6) -> np.ndarray:
        """Per-particle feasibility (n,) bool, mirroring ``prog.CheckSatisfied``.

        A particle passes when every constraint row satisfies ``lb - tol <= c <= ub + tol``
        and ``lower - tol <= x <= upper + tol``; NaN anywhere fails (as in Drake).
        """
        X = self._check_X(X)
        if not tol >= 0:
            raise ValueError(f"tol must be >= 0; received {tol}")
        with np.errstate(invalid="ignore"):
            ev = self._evaluate(X, gradients=False, check=False)
            ok = np.all((X >= self.lower - tol) & (X <= self.upper + tol), axis=1)
            ok &= np.all(np.abs(ev.equalities) <= tol, axis=1)
            ok &= np.all(ev.inequalities <= tol, axis=1)
        return ok

    def per_binding_violation(self, x: np.ndarray) -> Dict[str, float]:
        """Violation ``max(lb - c, c - ub, 0)`` of each binding at one point ``x`` (d,).

        Box bounds are reported per variable as ``"box <name>"``. NaN outputs give NaN.
        """
        x = np.asarray(x, dtype=float).reshape(-1)
        X = self._check_X(x.reshape(1, -1))
        out: Dict[str, float] = {}
        with np.errstate(invalid="ignore"):
            for e in self._constraints:
                vals, _ = self._eval_entry(e, X, gradients=False, check=False)
                viol = 0.0
                if e.eq_sel.size:
                    viol = max(viol, float(np.max(np.abs(vals[0, e.eq_sel] + e.eq_off))))
                if e.in_sel.size:
                    viol = max(viol, float(np.max(vals[0, e.in_sel] * e.in_sign + e.in_off)))
                if not np.all(np.isfinite(vals)):
                    viol = float("nan")
                out[e.name] = viol
            box = np.maximum(np.maximum(x - self.upper, self.lower - x), 0.0)
        for i in np.flatnonzero(np.isfinite(self.lower) | np.isfinite(self.upper)):
            out[f"box {self.decision_variables[i].get_name()}"] = float(box[i])
        return out

    def __repr__(self) -> str:
        return (f"ProgramAdapter(num_vars={self.num_vars}, costs={len(self._costs)}, "
                f"equalities={self.num_equalities}, inequalities={self.num_inequalities})")
