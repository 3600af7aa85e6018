"""The contract between a constrained target and the Stein core.

The core never sees a MathematicalProgram. It sees a :class:`BatchedProblem`: something that,
given all particles at once as an ``(n, d)`` array, returns the cost, the equality residuals
``h(x) = 0`` and the inequality residuals ``g(x) <= 0`` with their Jacobians, and a box
``lower <= x <= upper``. The Drake adapter (:mod:`drake_svgd.program`) is one implementation;
:class:`CallbackProblem` wraps plain numpy callbacks for users (and tests) without Drake.

Sign convention, in one place: an equality row is satisfied when ``h == 0``; an inequality row
is satisfied when ``g <= 0``. The violation of a particle is
``max(max |h|, max(g, 0), box excess)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "Evaluation",
    "BatchedProblem",
    "CallbackProblem",
    "max_violation",
    "stack_rows",
]


@dataclass(frozen=True)
class Evaluation:
    """Values (and optionally Jacobians) of cost and constraints at ``n`` particles.

    Shapes: ``cost`` (n,), ``cost_gradient`` (n, d); ``equalities`` (n, m_h),
    ``equality_jacobian`` (n, m_h, d); ``inequalities`` (n, m_g), ``inequality_jacobian``
    (n, m_g, d). The gradient fields are ``None`` when evaluated with ``gradients=False``.
    """

    cost: np.ndarray
    equalities: np.ndarray
    inequalities: np.ndarray
    cost_gradient: Optional[np.ndarray] = None
    equality_jacobian: Optional[np.ndarray] = None
    inequality_jacobian: Optional[np.ndarray] = None

    @property
    def has_gradients(self) -> bool:
        return self.cost_gradient is not None

    def take(self, rows) -> "Evaluation":
        """The evaluation of the particles ``rows`` (an index array or a mask)."""
        return Evaluation(*(_take(getattr(self, f), rows) for f in _FIELDS))

    def where(self, rows: np.ndarray, other: "Evaluation") -> "Evaluation":
        """This evaluation with the particles of the mask ``rows`` taken from ``other``."""
        def pick(a, b):
            if a is None or b is None:
                return None
            if _constant_rows(a) and _constant_rows(b) and np.array_equal(a[:1], b[:1]):
                return a          # one broadcast row (a constant Jacobian): nothing to mix
            out = np.array(a, copy=True)
            out[rows] = b[rows]
            return out
        return Evaluation(*(pick(getattr(self, f), getattr(other, f)) for f in _FIELDS))


_FIELDS = ("cost", "equalities", "inequalities", "cost_gradient", "equality_jacobian",
           "inequality_jacobian")


def _constant_rows(a: np.ndarray) -> bool:
    """A row broadcast over the particles (stride 0), as constant Jacobians are returned."""
    return a.ndim > 1 and a.shape[0] > 0 and a.strides[0] == 0


def _take(a, rows):
    if a is None:
        return None
    if _constant_rows(a):
        return np.broadcast_to(a[0], (np.arange(a.shape[0])[rows].size,) + a.shape[1:])
    return a[rows]


def stack_rows(n: int, pieces) -> Optional[Evaluation]:
    """One evaluation of ``n`` particles from ``(indices, evaluation)`` pieces.

    A per-particle step rule accepts each particle at its own trial; the accepted points'
    evaluation is assembled from the trials' rows. Rows no piece covers are NaN (the
    caller keeps those particles' own evaluation); None when there is no piece.
    """
    pieces = [(np.asarray(i, dtype=int), E) for i, E in pieces if E is not None]
    if not pieces:
        return None

    def stack(field):
        arrays = [getattr(E, field) for _, E in pieces]
        if any(a is None for a in arrays):
            return None
        if all(_constant_rows(a) or a.shape[0] == 0 for a in arrays) and any(
                _constant_rows(a) for a in arrays):
            first = next(a for a in arrays if _constant_rows(a))
            return np.broadcast_to(first[0], (n,) + first.shape[1:])
        out = np.full((n,) + arrays[0].shape[1:], np.nan)
        for (indices, _), a in zip(pieces, arrays):
            out[indices] = a
        return out
    return Evaluation(*(stack(f) for f in _FIELDS))


@runtime_checkable
class BatchedProblem(Protocol):
    """What the Stein core needs from a constrained target.

    Attributes
    ----------
    num_vars : int
        Dimension ``d`` of a particle.
    lower, upper : (d,) arrays
        Box bounds; ``-inf``/``inf`` where a side is absent.
    num_equalities, num_inequalities : int
        Row counts ``m_h`` and ``m_g``.
    """

    num_vars: int
    lower: np.ndarray
    upper: np.ndarray
    num_equalities: int
    num_inequalities: int

    def evaluate(self, X: np.ndarray, gradients: bool = True) -> Evaluation:
        """Evaluate at particles ``X`` of shape (n, d)."""
        ...


def max_violation(evaluation: Evaluation, X: np.ndarray, lower: np.ndarray,
                  upper: np.ndarray) -> np.ndarray:
    """Per-particle max constraint violation (n,), box included."""
    n = X.shape[0]
    v = np.zeros(n)
    if evaluation.equalities.shape[1]:
        v = np.maximum(v, np.abs(evaluation.equalities).max(axis=1))
    if evaluation.inequalities.shape[1]:
        v = np.maximum(v, evaluation.inequalities.max(axis=1))
    box = np.maximum(X - upper, lower - X)
    if box.shape[1]:
        v = np.maximum(v, box.max(axis=1))
    return np.maximum(v, 0.0)


def _empty_rows(n: int, d: int, gradients: bool):
    return np.zeros((n, 0)), (np.zeros((n, 0, d)) if gradients else None)


@dataclass
class CallbackProblem:
    """A :class:`BatchedProblem` from plain vectorised numpy callbacks.

    Each callback takes ``X`` (n, d) and returns ``(values, jacobian)``: the cost callback
    ``(n,)`` and ``(n, d)``; the constraint callbacks ``(n, m)`` and ``(n, m, d)``. They
    return the Jacobians whatever is asked, so gradients come free with the values.
    """

    gradients_are_free = True

    num_vars: int
    cost: Callable[[np.ndarray], tuple]
    equalities: Optional[Callable[[np.ndarray], tuple]] = None
    inequalities: Optional[Callable[[np.ndarray], tuple]] = None
    lower: Optional[np.ndarray] = None
    upper: Optional[np.ndarray] = None
    num_equalities: int = field(init=False, default=0)
    num_inequalities: int = field(init=False, default=0)

    def __post_init__(self):
        d = self.num_vars
        self.lower = (np.full(d, -np.inf) if self.lower is None
                      else np.broadcast_to(np.asarray(self.lower, float), (d,)).copy())
        self.upper = (np.full(d, np.inf) if self.upper is None
                      else np.broadcast_to(np.asarray(self.upper, float), (d,)).copy())
        probe = np.zeros((1, d))
        probe = np.clip(probe, self.lower, self.upper)
        if self.equalities is not None:
            self.num_equalities = np.asarray(self.equalities(probe)[0]).shape[1]
        if self.inequalities is not None:
            self.num_inequalities = np.asarray(self.inequalities(probe)[0]).shape[1]

    def evaluate(self, X: np.ndarray, gradients: bool = True) -> Evaluation:
        n, d = X.shape
        f, df = self.cost(X)
        if self.equalities is not None:
            h, Jh = self.equalities(X)
        else:
            h, Jh = _empty_rows(n, d, gradients)
        if self.inequalities is not None:
            g, Jg = self.inequalities(X)
        else:
            g, Jg = _empty_rows(n, d, gradients)
        return Evaluation(
            cost=np.asarray(f, float).reshape(n),
            equalities=np.asarray(h, float).reshape(n, -1),
            inequalities=np.asarray(g, float).reshape(n, -1),
            cost_gradient=np.asarray(df, float).reshape(n, d) if gradients else None,
            equality_jacobian=(np.asarray(Jh, float).reshape(n, -1, d) if gradients else None),
            inequality_jacobian=(np.asarray(Jg, float).reshape(n, -1, d) if gradients else None),
        )
