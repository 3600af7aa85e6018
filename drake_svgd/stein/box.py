"""Box bounds ``lower <= y <= upper``: projection, or a smooth map y = m(x) with its Jacobian.

A box part (``Clip()``, ``Mirror()``, ``Tanh()``, ``Sigmoid()``, ``Sin()``,
``AsInequalities()``; a recipe may name them: "project", "reflect", "tanh", "sigmoid", "sin",
"inequalities") is bound to a problem by ``bind(problem) -> (problem, handler)``. The handler
relates the particle space x (where SVGD moves) to the problem space y (where costs and
constraints are evaluated), and says what the box does to a step:

* ``to_problem(X) -> Y`` and ``to_particles(Y) -> X`` (inverse, for initial particles);
* ``derivative(X) -> (n, d)``: the diagonal Jacobian dy/dx; ``through(J, dy_dx)`` a residual
  Jacobian in particle space;
* ``log_det(X) -> (value (n,), gradient (n, d))``: log |det dy/dx|, so that a density is
  right in particle space: p_x(x) = p_y(m(x)) |det m'(x)| (Alg. 2's m);
* ``project(X)``: applied after every step (Alg. 1's b: clipping for the projection);
* ``held(X, direction)``: the coordinates on a bound that the direction pushes through
  (None for a map: it has no bound in particle space); the metric is solved without them;
* ``to_bounds(X, phi, eps)``: the coordinates a trial ``X + eps phi`` pushes through a
  bound, and the direction that takes them exactly to it at that trial (None for a map);
* ``projected(X, phi)``: phi without the parts that push through a bound;
* ``user_evaluation(E)``: an evaluation of the bound problem as the user's problem's rows.

Maps act on coordinates bounded on both sides; a coordinate bounded on one side only is
clipped (a map to a half line would distort the density for no gain here), and unbounded
coordinates pass through.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

INITIAL_FRACTION = 0.99

__all__ = ["Projection", "Reflection", "TanhMap", "SigmoidMap", "SinMap", "BOX_HANDLERS",
           "make_box_handler", "Clip", "Mirror", "Tanh", "Sigmoid", "Sin",
           "AsInequalities", "InequalityBox", "BOX_PARTS", "make_box"]


@dataclass(frozen=True)
class Projection:
    """Particles live in the problem space; clip to the box after each step (Alg. 1 b)."""

    lower: np.ndarray
    upper: np.ndarray
    name = "project"

    def to_problem(self, X: np.ndarray) -> np.ndarray:
        return X

    def to_particles(self, Y: np.ndarray) -> np.ndarray:
        return np.clip(Y, self.lower, self.upper)

    def derivative(self, X: np.ndarray) -> np.ndarray:
        return np.ones_like(X)

    def through(self, J: np.ndarray, dy_dx: np.ndarray) -> np.ndarray:
        # dy/dx is one: the product would be a copy of each (n, m, d) Jacobian.
        return J

    def log_det(self, X: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        return np.zeros(X.shape[0]), np.zeros_like(X)

    def project(self, X: np.ndarray) -> np.ndarray:
        return np.clip(X, self.lower, self.upper)

    def held(self, X: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Coordinates on a bound that ``direction`` pushes through (a fixed variable,
        lower = upper, always): projected Newton solves the metric without them."""
        return (((X <= self.lower) & (direction < 0))
                | ((X >= self.upper) & (direction > 0)))

    def to_bounds(self, X: np.ndarray, phi: np.ndarray, eps: np.ndarray):
        """(crossing (n, d), phi_to_bound (n, d)) for the trial ``X + eps phi`` (eps (n, 1)),
        or None when no coordinate crosses."""
        with np.errstate(invalid="ignore", over="ignore"):
            trial = X + eps * phi
        below = (phi < 0) & (trial < self.lower)
        above = (phi > 0) & (trial > self.upper)
        crossing = below | above
        if not crossing.any():
            return None
        with np.errstate(invalid="ignore", over="ignore"):
            to_bound = (np.where(below, self.lower, self.upper) - X) / eps
        return crossing, to_bound

    def projected(self, X: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """phi without the coordinates pushing through the bound they sit on, so the slope
        and |phi|^2 a line search sees match the step it can take."""
        return np.where(self.held(X, phi), 0.0, phi)

    def user_evaluation(self, E):
        return E


@dataclass(frozen=True)
class Reflection(Projection):
    """Particles live in the problem space; a step through a bound is mirrored back inside.

    Projection stacks every particle that a cost pushes outward onto the face (an atom the
    target does not have); reflection keeps them inside at the distance they overshot, so a
    density that is large at a bound stays a density there.
    """

    name = "reflect"

    def to_particles(self, Y: np.ndarray) -> np.ndarray:
        return self.project(Y)

    def project(self, X: np.ndarray) -> np.ndarray:
        lo, up = self.lower, self.upper
        X = np.where(X < lo, 2 * lo - X, X)
        X = np.where(X > up, 2 * up - X, X)
        # An overshoot of more than the width folds again; clip what is still outside.
        return np.clip(X, lo, up)

    # A reflected step does not stop at a bound: nothing is held there.
    def held(self, X: np.ndarray, direction: np.ndarray) -> None:
        return None

    def to_bounds(self, X: np.ndarray, phi: np.ndarray, eps: np.ndarray) -> None:
        return None

    def projected(self, X: np.ndarray, phi: np.ndarray) -> np.ndarray:
        return phi


@dataclass(frozen=True)
class _Map:
    """Shared machinery: a map on the two-sided coordinates, clipping on one-sided ones."""

    lower: np.ndarray
    upper: np.ndarray
    include_log_det: bool = True

    @property
    def _mapped(self) -> np.ndarray:
        return np.isfinite(self.lower) & np.isfinite(self.upper) & (self.upper > self.lower)

    @property
    def _centre(self):
        m = self._mapped
        return np.where(m, 0.5 * (np.where(m, self.lower, 0.0) + np.where(m, self.upper, 0.0)),
                        0.0)

    @property
    def _radius(self):
        m = self._mapped
        return np.where(m, 0.5 * (np.where(m, self.upper, 1.0) - np.where(m, self.lower, -1.0)),
                        1.0)

    def to_problem(self, X: np.ndarray) -> np.ndarray:
        Y = np.where(self._mapped, self._centre + self._radius * self._unit(X), X)
        return np.clip(Y, self.lower, self.upper)

    def to_particles(self, Y: np.ndarray) -> np.ndarray:
        # The inverse of an asymptotic map is infinite at the bounds, and a particle far out
        # in x barely moves (its Stein update is its own gradient / n), so initial particles
        # are placed inside the inner 99 % of each mapped interval.
        u = np.clip((Y - self._centre) / self._radius, -INITIAL_FRACTION, INITIAL_FRACTION)
        return np.where(self._mapped, self._unit_inverse(u), np.clip(Y, self.lower, self.upper))

    def derivative(self, X: np.ndarray) -> np.ndarray:
        return np.where(self._mapped, self._radius * self._unit_derivative(X), 1.0)

    def through(self, J: np.ndarray, dy_dx: np.ndarray) -> np.ndarray:
        return J * dy_dx[:, None, :]

    def held(self, X: np.ndarray, direction: np.ndarray) -> None:
        return None          # no bound in particle space

    def to_bounds(self, X: np.ndarray, phi: np.ndarray, eps: np.ndarray) -> None:
        return None

    def projected(self, X: np.ndarray, phi: np.ndarray) -> np.ndarray:
        return phi

    def user_evaluation(self, E):
        return E

    def log_det(self, X: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        if not self.include_log_det:
            return np.zeros(X.shape[0]), np.zeros_like(X)
        value, grad = self._unit_log_derivative(X)
        value = np.where(self._mapped, value + np.log(self._radius), 0.0)
        return value.sum(axis=1), np.where(self._mapped, grad, 0.0)

    def project(self, X: np.ndarray) -> np.ndarray:
        return np.where(self._mapped, X, np.clip(X, self.lower, self.upper))


class TanhMap(_Map):
    """y = c + r tanh(x): smooth, one-to-one, reaches the bounds only asymptotically."""

    name = "tanh"

    def _unit(self, X):
        return np.tanh(X)

    def _unit_inverse(self, u):
        return np.arctanh(u)

    def _unit_derivative(self, X):
        t = np.tanh(X)
        return 1.0 - t * t

    def _unit_log_derivative(self, X):
        # log(1 - tanh^2 x) = 2 (log 2 - x - softplus(-2x)), stable for large |x|.
        ax = np.abs(X)
        value = 2.0 * (np.log(2.0) - ax - np.log1p(np.exp(-2.0 * ax)))
        return value, -2.0 * np.tanh(X)


class SigmoidMap(_Map):
    """y = lower + (upper - lower) sigmoid(x), i.e. c + r (2 sigmoid(x) - 1)."""

    name = "sigmoid"

    def _unit(self, X):
        return 2.0 / (1.0 + np.exp(-X)) - 1.0

    def _unit_inverse(self, u):
        return np.log1p(u) - np.log1p(-u)

    def _unit_derivative(self, X):
        s = 1.0 / (1.0 + np.exp(-X))
        return 2.0 * s * (1.0 - s)

    def _unit_log_derivative(self, X):
        ax = np.abs(X)
        value = np.log(2.0) - ax - 2.0 * np.log1p(np.exp(-ax))
        s = 1.0 / (1.0 + np.exp(-X))
        return value, 1.0 - 2.0 * s


class SinMap(_Map):
    """y = c + r sin(x): reaches the bounds, but is periodic (several equivalent regions)."""

    name = "sin"

    def _unit(self, X):
        return np.sin(X)

    def _unit_inverse(self, u):
        return np.arcsin(u)

    def _unit_derivative(self, X):
        return np.cos(X)

    def _unit_log_derivative(self, X):
        c = np.cos(X)
        with np.errstate(divide="ignore"):
            value = np.log(np.maximum(np.abs(c), 1e-300))
        return value, -np.tan(X)


BOX_HANDLERS = {"project": Projection, "reflect": Reflection, "tanh": TanhMap,
                "sigmoid": SigmoidMap, "sin": SinMap}


class InequalityBox:
    """A problem whose finite box sides are inequality rows, with a free box.

    The p method's ``AsInequalities()`` box: the formulation then treats bounds like any
    other inequality."""

    def __init__(self, problem):
        self.inner = problem
        d = problem.num_vars
        self.num_vars = d
        self.num_equalities = problem.num_equalities
        self.gradients_are_free = bool(getattr(problem, "gradients_are_free", False))
        lo, up = np.asarray(problem.lower, float), np.asarray(problem.upper, float)
        self._lo_idx = np.flatnonzero(np.isfinite(lo))
        self._up_idx = np.flatnonzero(np.isfinite(up))
        self._lo, self._up = lo[self._lo_idx], up[self._up_idx]
        self.num_inequalities = (problem.num_inequalities + self._lo_idx.size
                                 + self._up_idx.size)
        self.lower = np.full(d, -np.inf)
        self.upper = np.full(d, np.inf)
        rows = np.zeros((self._lo_idx.size + self._up_idx.size, d))
        rows[np.arange(self._lo_idx.size), self._lo_idx] = -1.0
        rows[self._lo_idx.size + np.arange(self._up_idx.size), self._up_idx] = 1.0
        self._box_jacobian = rows

    def evaluate(self, X: np.ndarray, gradients: bool = True):
        from .problem import Evaluation
        E = self.inner.evaluate(X, gradients)
        g_box = np.concatenate([self._lo - X[:, self._lo_idx], X[:, self._up_idx] - self._up],
                               axis=1)
        g = np.concatenate([E.inequalities, g_box], axis=1)
        Jg = None
        if gradients:
            Jg = np.concatenate([E.inequality_jacobian, np.broadcast_to(
                self._box_jacobian, (X.shape[0],) + self._box_jacobian.shape)], axis=1)
        return Evaluation(E.cost, E.equalities, g, E.cost_gradient, E.equality_jacobian, Jg)

    def strip(self, E):
        """The inner problem's rows of an evaluation of this one."""
        from .problem import Evaluation
        m = self.inner.num_inequalities
        return Evaluation(E.cost, E.equalities, E.inequalities[:, :m], E.cost_gradient,
                          E.equality_jacobian,
                          None if E.inequality_jacobian is None else E.inequality_jacobian[:, :m])


class _StrippingProjection(Projection):
    """The projection of an :class:`InequalityBox` (a free box), reporting the user's rows."""

    def __init__(self, problem: InequalityBox):
        super().__init__(problem.lower, problem.upper)
        object.__setattr__(self, "_problem", problem)

    def user_evaluation(self, E):
        return self._problem.strip(E)


# ---------------------------------------------------------------------------- the parts
@dataclass(frozen=True)
class Clip:
    """Clip to the box after every step (the Q method's, Alg. 1)."""

    name = "project"

    def bind(self, problem):
        return problem, Projection(problem.lower, problem.upper)


@dataclass(frozen=True)
class Mirror:
    """Mirror a step through a bound back inside (see :class:`Reflection`)."""

    name = "reflect"

    def bind(self, problem):
        return problem, Reflection(problem.lower, problem.upper)


@dataclass(frozen=True)
class Tanh:
    """y = c + r tanh(x) on the two-sided coordinates (the p method's, Alg. 2);
    ``include_log_det``: the density in x carries log |det m'(x)|."""

    include_log_det: bool = True
    name = "tanh"

    def bind(self, problem):
        return problem, TanhMap(problem.lower, problem.upper, self.include_log_det)


@dataclass(frozen=True)
class Sigmoid(Tanh):
    """y = lower + (upper - lower) sigmoid(x)."""

    name = "sigmoid"

    def bind(self, problem):
        return problem, SigmoidMap(problem.lower, problem.upper, self.include_log_det)


@dataclass(frozen=True)
class Sin(Tanh):
    """y = c + r sin(x): reaches the bounds, periodic."""

    name = "sin"

    def bind(self, problem):
        return problem, SinMap(problem.lower, problem.upper, self.include_log_det)


@dataclass(frozen=True)
class AsInequalities:
    """The box's finite sides as inequality rows of the problem (:class:`InequalityBox`),
    the particles free: the formulation treats bounds like any other row."""

    name = "inequalities"

    def bind(self, problem):
        wrapped = InequalityBox(problem)
        return wrapped, _StrippingProjection(wrapped)


BOX_PARTS = {"project": Clip, "reflect": Mirror, "tanh": Tanh, "sigmoid": Sigmoid,
             "sin": Sin, "inequalities": AsInequalities}


def make_box(box):
    """The box part named ``box`` (one of :data:`BOX_PARTS`), or ``box`` itself."""
    if isinstance(box, str):
        try:
            return BOX_PARTS[box]()
        except KeyError:
            raise ValueError(f"unknown `box` {box!r}; expected one of {tuple(BOX_PARTS)} "
                             "or a box part (e.g. Tanh(include_log_det=False))") from None
    if not callable(getattr(box, "bind", None)):
        raise ValueError(f"`box` must be one of {tuple(BOX_PARTS)} or a box part with "
                         f"bind(problem), got {type(box).__name__}")
    return box


def make_box_handler(name: str, lower: np.ndarray, upper: np.ndarray,
                     include_log_det: bool = True):
    """Box handler by name: ``project``, ``tanh``, ``sigmoid`` or ``sin``."""
    if name in ("project", "reflect"):
        return BOX_HANDLERS[name](lower, upper)
    try:
        cls = BOX_HANDLERS[name]
    except KeyError:
        raise ValueError(f"unknown `box` handler {name!r}; expected one of "
                         f"{tuple(BOX_HANDLERS) + ('inequalities',)}") from None
    return cls(lower, upper, include_log_det)
