"""Soft-constraint formulations L_theta(h, g) and their parameter updates.

Each formulation is a small pure object with

* ``init(num_sets, m_h, m_g) -> params``: a NamedTuple of arrays whose leading axis is the
  number of parameter sets: n for the Q method (one set per particle), 1 for the p method
  (one set shared by all particles);
* ``evaluate(params, h, g) -> (L, dL_dh, dL_dg)``: the penalty per particle (n,) and its
  derivatives with respect to the residuals (n, m_h), (n, m_g), elementwise, so the driver
  applies the chain rule with the Jacobians once;
* ``update(params, h, g) -> params``: the outer-loop update; with one shared set the
  per-particle candidate values are pooled over particles by the formulation's ``pooling``
  (``"min"``: the candidate of the particle least in violation, as the paper; ``"max"``,
  ``"mean"``);
* ``saturated(params) -> bool``: the schedule is at its limit;
* ``at_alpha(alpha)``: the formulation with its :class:`PerAlpha` values resolved (a penalty
  given as a multiple of alpha keeps its ratio to alpha f whatever alpha is);
* ``summary(params) -> dict``: a few numbers for the history.

Residual convention: ``h == 0`` and ``g <= 0`` are satisfied (see ``stein.problem``).

Note on pooling (the paper's Sec. IV-B says the same): with ``"min"`` pooling a shared inequality
multiplier becomes ``max(min_i(gamma + 2 d g_i), 0)``, which is 0 as soon as any particle
satisfies that row, so the p method's augmented Lagrangian then equals the quadratic penalty
on that row. ``tests/test_formulations.py`` pins this.
"""
from __future__ import annotations

import copy
from typing import NamedTuple, Protocol

import numpy as np

from .registry import build_named

__all__ = [
    "Formulation",
    "PerAlpha",
    "AugmentedLagrangian",
    "QuadraticPenalty",
    "LogBarrier",
    "RelaxedLogBarrier",
    "FORMULATIONS",
    "make_formulation",
    "POOLINGS",
]

POOLINGS = ("min", "max", "mean")


class Formulation(Protocol):
    name: str
    pooling: str

    def init(self, num_sets: int, m_h: int, m_g: int): ...

    def evaluate(self, params, h: np.ndarray, g: np.ndarray): ...

    def update(self, params, h: np.ndarray, g: np.ndarray): ...

    def summary(self, params) -> dict: ...

    def saturated(self, params) -> bool:
        """True when the schedule has reached its limit (further updates change little)."""
        ...

    def at_alpha(self, alpha: float) -> "Formulation": ...


class PerAlpha(float):
    """A penalty given as a multiple of alpha: ``PerAlpha(100.0)`` is 100 alpha in a run at
    alpha (the violation left at a penalty c scales with alpha / c)."""

    def __repr__(self) -> str:
        return f"PerAlpha({float(self)!r})"


def _resolved(value, alpha: float) -> float:
    return float(value) * alpha if isinstance(value, PerAlpha) else value


#: The fields a formulation's schedule is made of (kept when a recipe switches the
#: formulation by name: ``RECIPES["hybrid"].replace(formulation="quadratic_penalty")``).
SCHEDULE_FIELDS = ("initial_penalty", "penalty_growth", "max_penalty", "pooling")


def _pool(candidates: np.ndarray, violation: np.ndarray, num_sets: int, pooling: str):
    """Reduce per-particle candidates (n, m) to ``num_sets`` rows.

    With one set per particle nothing is pooled. Otherwise, per row, take the candidate of
    the particle with the smallest (``min``) or largest (``max``) violation, or the mean.
    """
    if num_sets == candidates.shape[0] and num_sets != 1:
        return candidates
    if candidates.shape[1] == 0:
        return candidates[:1]
    if pooling == "mean":
        return candidates.mean(axis=0, keepdims=True)
    if pooling == "min":
        idx = np.argmin(violation, axis=0)
    elif pooling == "max":
        idx = np.argmax(violation, axis=0)
    else:
        raise ValueError(f"`pooling` must be one of {POOLINGS}, got {pooling!r}")
    return candidates[idx, np.arange(candidates.shape[1])][None, :]


def _grow(value: np.ndarray, factor: float, cap: float) -> np.ndarray:
    return np.minimum(value * factor, cap)


def _check_positive(**kwargs):
    for name, value in kwargs.items():
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"`{name}` must be positive and finite, got {value}")


class _Pooled:
    """The pooling of a shared parameter set, and the resolution of :class:`PerAlpha`."""

    def _set_pooling(self, pooling: str) -> None:
        if pooling not in POOLINGS:
            raise ValueError(f"`pooling` must be one of {POOLINGS}, got {pooling!r}")
        self.pooling = pooling

    def at_alpha(self, alpha: float):
        """A copy with every :class:`PerAlpha` value times ``alpha`` (itself if none)."""
        values = {k: v for k, v in vars(self).items() if isinstance(v, PerAlpha)}
        if not values:
            return self
        out = copy.copy(self)
        for k, v in values.items():
            setattr(out, k, _resolved(v, alpha))
        return out

    def schedule(self) -> dict:
        """The schedule's fields (:data:`SCHEDULE_FIELDS`) this formulation has."""
        return {k: getattr(self, k) for k in SCHEDULE_FIELDS if hasattr(self, k)}

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items())
        return f"{type(self).__name__}({fields})"

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and vars(self) == vars(other)

    def __hash__(self) -> int:
        return hash((type(self).__name__,) + tuple(sorted(map(repr, vars(self).items()))))


class _PenaltySchedule(_Pooled):
    """The growing penalty shared by the augmented Lagrangian and the quadratic penalty."""

    def __init__(self, initial_penalty: float, penalty_growth: float, max_penalty: float,
                 pooling: str = "min"):
        _check_positive(initial_penalty=initial_penalty, penalty_growth=penalty_growth,
                        max_penalty=max_penalty)
        self.initial_penalty = initial_penalty
        self.penalty_growth = penalty_growth
        self.max_penalty = max_penalty
        self._set_pooling(pooling)

    def _initial(self, num_sets: int) -> np.ndarray:
        return np.full((num_sets, 1), self.initial_penalty)

    def _grown(self, penalty: np.ndarray) -> np.ndarray:
        return _grow(penalty, self.penalty_growth, self.max_penalty)

    def saturated(self, params) -> bool:
        return bool(np.all(params.c >= self.max_penalty) and np.all(params.d >= self.max_penalty))


class AugmentedLagrangianParams(NamedTuple):
    lam: np.ndarray     # (P, m_h) equality multipliers
    gamma: np.ndarray   # (P, m_g) inequality multipliers, >= 0
    c: np.ndarray       # (P, 1) equality penalty
    d: np.ndarray       # (P, 1) inequality penalty


class AugmentedLagrangian(_PenaltySchedule):
    """Toussaint's augmented Lagrangian (paper Eq. 10).

    L = lam.h + gamma.g + c sum h^2 + d sum [g > 0 or gamma > 0] g^2.
    Outer update: lam += 2 c h, gamma = max(gamma + 2 d g, 0), then c, d *= growth (capped).
    """

    name = "augmented_lagrangian"

    def __init__(self, initial_penalty: float = 1.0, penalty_growth: float = 4.0,
                 max_penalty: float = 1e6, pooling: str = "min"):
        super().__init__(initial_penalty, penalty_growth, max_penalty, pooling)

    def init(self, num_sets: int, m_h: int, m_g: int) -> AugmentedLagrangianParams:
        return AugmentedLagrangianParams(
            lam=np.zeros((num_sets, m_h)), gamma=np.zeros((num_sets, m_g)),
            c=self._initial(num_sets), d=self._initial(num_sets))

    def evaluate(self, params: AugmentedLagrangianParams, h: np.ndarray, g: np.ndarray):
        active = (g > 0) | (params.gamma > 0)
        ga = np.where(active, g, 0.0)
        L = (np.sum(params.lam * h, axis=1) + params.c[:, 0] * np.sum(h * h, axis=1)
             + np.sum(params.gamma * g, axis=1) + params.d[:, 0] * np.sum(ga * ga, axis=1))
        return L, params.lam + 2.0 * params.c * h, params.gamma + 2.0 * params.d * ga

    def update(self, params: AugmentedLagrangianParams, h: np.ndarray,
               g: np.ndarray) -> AugmentedLagrangianParams:
        P = params.c.shape[0]
        lam = _pool(params.lam + 2.0 * params.c * h, np.abs(h), P, self.pooling)
        gamma = np.maximum(_pool(params.gamma + 2.0 * params.d * g, g, P, self.pooling), 0.0)
        return AugmentedLagrangianParams(lam=lam, gamma=gamma, c=self._grown(params.c),
                                         d=self._grown(params.d))

    def summary(self, params: AugmentedLagrangianParams) -> dict:
        return {"penalty": float(np.max(params.c)),
                "max_abs_lambda": float(np.max(np.abs(params.lam), initial=0.0)),
                "max_gamma": float(np.max(params.gamma, initial=0.0))}


class PenaltyParams(NamedTuple):
    c: np.ndarray  # (P, 1) equality penalty
    d: np.ndarray  # (P, 1) inequality penalty


class QuadraticPenalty(_PenaltySchedule):
    """L = c sum h^2 + d sum max(g, 0)^2; c, d *= growth each outer iteration."""

    name = "quadratic_penalty"

    def __init__(self, initial_penalty: float = 1.0, penalty_growth: float = 4.0,
                 max_penalty: float = 1e8, pooling: str = "min"):
        super().__init__(initial_penalty, penalty_growth, max_penalty, pooling)

    def init(self, num_sets: int, m_h: int, m_g: int) -> PenaltyParams:
        return PenaltyParams(c=self._initial(num_sets), d=self._initial(num_sets))

    def evaluate(self, params: PenaltyParams, h: np.ndarray, g: np.ndarray):
        gp = np.maximum(g, 0.0)
        L = params.c[:, 0] * np.sum(h * h, axis=1) + params.d[:, 0] * np.sum(gp * gp, axis=1)
        return L, 2.0 * params.c * h, 2.0 * params.d * gp

    def update(self, params: PenaltyParams, h, g) -> PenaltyParams:
        return PenaltyParams(c=self._grown(params.c), d=self._grown(params.d))

    def summary(self, params: PenaltyParams) -> dict:
        return {"penalty": float(np.max(params.c))}


class BarrierParams(NamedTuple):
    mu: np.ndarray     # (P, 1) barrier weight
    delta: np.ndarray  # (P, 1) relaxation width (unused by the plain log barrier)
    c: np.ndarray      # (P, 1) quadratic penalty on equalities


class LogBarrier(_Pooled):
    """L = -mu sum log(-g) + c sum h^2 (paper Eq. 11); mu *= barrier_decay, c *= penalty_growth.

    A barrier has no value outside the interior: ``evaluate`` returns ``inf`` there (a line
    search then rejects the step). It needs a strictly feasible start: the driver raises, or
    runs the feasibility phase when asked. Equalities cannot be barriers; they get a
    quadratic penalty.
    """

    name = "log_barrier"
    needs_interior_start = True

    def __init__(self, initial_barrier: float = 1.0, barrier_decay: float = 0.3,
                 min_barrier: float = 1e-6, initial_penalty: float = 1.0,
                 penalty_growth: float = 4.0, max_penalty: float = 1e8,
                 pooling: str = "min"):
        _check_positive(initial_barrier=initial_barrier, barrier_decay=barrier_decay,
                        min_barrier=min_barrier, initial_penalty=initial_penalty,
                        penalty_growth=penalty_growth, max_penalty=max_penalty)
        self.initial_barrier = initial_barrier
        self.barrier_decay = barrier_decay
        self.min_barrier = min_barrier
        self.initial_penalty = initial_penalty
        self.penalty_growth = penalty_growth
        self.max_penalty = max_penalty
        self._set_pooling(pooling)

    def init(self, num_sets: int, m_h: int, m_g: int) -> BarrierParams:
        return BarrierParams(mu=np.full((num_sets, 1), self.initial_barrier),
                             delta=np.zeros((num_sets, 1)),
                             c=np.full((num_sets, 1), self.initial_penalty))

    def _barrier(self, params, g):
        with np.errstate(divide="ignore", invalid="ignore"):
            inside = g < 0
            value = np.where(inside, -np.log(np.where(inside, -g, 1.0)), np.inf)
            slope = np.where(inside, -1.0 / np.where(inside, g, -1.0), np.inf)
        return value, slope

    def evaluate(self, params: BarrierParams, h: np.ndarray, g: np.ndarray):
        value, slope = self._barrier(params, g)
        L = params.mu[:, 0] * np.sum(value, axis=1) + params.c[:, 0] * np.sum(h * h, axis=1)
        return L, 2.0 * params.c * h, params.mu * slope

    def update(self, params: BarrierParams, h, g) -> BarrierParams:
        return params._replace(
            mu=np.maximum(params.mu * self.barrier_decay, self.min_barrier),
            c=_grow(params.c, self.penalty_growth, self.max_penalty))

    def saturated(self, params: BarrierParams) -> bool:
        return bool(np.all(params.mu <= self.min_barrier) and np.all(params.c >= self.max_penalty))

    def summary(self, params: BarrierParams) -> dict:
        return {"barrier": float(np.max(params.mu)), "penalty": float(np.max(params.c))}


class RelaxedLogBarrier(LogBarrier):
    """Log barrier for g <= -delta, a quadratic extension beyond (paper Eqs. 12-13).

    D(g) = -log(-g) for g <= -delta, else 1/2 (((g + 2 delta)/delta)^2 - 1) - log(delta);
    value and slope are continuous at g = -delta (Hauser & Saccon), so an infeasible start
    is allowed.
    Outer update: mu *= barrier_decay, delta *= delta_decay.
    """

    name = "relaxed_log_barrier"
    needs_interior_start = False

    def __init__(self, initial_barrier: float = 1.0, barrier_decay: float = 0.3,
                 min_barrier: float = 1e-6, initial_delta: float = 0.1,
                 delta_decay: float = 0.5, min_delta: float = 1e-8,
                 initial_penalty: float = 1.0, penalty_growth: float = 4.0,
                 max_penalty: float = 1e8, pooling: str = "min"):
        super().__init__(initial_barrier, barrier_decay, min_barrier, initial_penalty,
                         penalty_growth, max_penalty, pooling)
        _check_positive(initial_delta=initial_delta, delta_decay=delta_decay,
                        min_delta=min_delta)
        self.initial_delta = initial_delta
        self.delta_decay = delta_decay
        self.min_delta = min_delta

    def init(self, num_sets: int, m_h: int, m_g: int) -> BarrierParams:
        return super().init(num_sets, m_h, m_g)._replace(
            delta=np.full((num_sets, 1), self.initial_delta))

    def _barrier(self, params, g):
        delta = params.delta
        far = g <= -delta
        safe = np.where(far, g, -1.0)
        t = (g + 2.0 * delta) / delta
        value = np.where(far, -np.log(-safe), 0.5 * (t * t - 1.0) - np.log(delta))
        slope = np.where(far, -1.0 / safe, t / delta)
        return value, slope

    def update(self, params: BarrierParams, h, g) -> BarrierParams:
        return super().update(params, h, g)._replace(
            delta=np.maximum(params.delta * self.delta_decay, self.min_delta))

    def summary(self, params: BarrierParams) -> dict:
        return {**super().summary(params), "delta": float(np.max(params.delta))}


FORMULATIONS = {
    "augmented_lagrangian": AugmentedLagrangian,
    "log_barrier": LogBarrier,
    "relaxed_log_barrier": RelaxedLogBarrier,
    "quadratic_penalty": QuadraticPenalty,
}


def make_formulation(name_or_object, **parameters) -> Formulation:
    """A formulation from its name (see ``FORMULATIONS``) and its parameters, or a ready
    object."""
    return build_named(FORMULATIONS, name_or_object, parameters, "formulation")
