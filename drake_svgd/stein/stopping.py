"""Inner-loop convergence tests: is a step quiet?

The driver counts quiet steps; ``inner_patience`` quiet steps in a row (after
``inner_min_steps``) end the inner loop as converged.

* :class:`DisplacementTest`: the RMS displacement of a step is below ``tolerance`` times the
  particles' RMS spread, and the step size has not collapsed below ``collapsed_step_ratio``
  times the largest accepted so far (a stiff particle can force a tiny shared step while the
  others still move).
* :class:`StationarityTest`: the mean over particles of phi_i . r_i (r_i the direction before
  the preconditioner; with the Gauss-Newton metric the squared Newton decrement, in units of
  U) is below ``tolerance``. It tests the direction, not the step, so a small step from a
  grown penalty does not fake convergence, and a step that no size passes still counts as
  converged when the direction passes (the decrease left is below the objective's rounding).

Each test also says when the run (the outer loop) is done: at the end of a converged inner
loop where every particle is within ``phase_tolerance`` of the set (None: the run's own
tolerance; a looser one leaves the last stretch to the finish parts), or, with
``stop_at_limit``, once the formulation's schedule is at its limit (more outer iterations
would repeat the same inner problem).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .base import StepInfo

__all__ = ["DisplacementTest", "StationarityTest", "RelativeStationarityTest", "STOPPING_TESTS",
           "spread"]


def spread(X: np.ndarray) -> float:
    """RMS distance of the particles to their mean (1 for a collapsed set)."""
    s = float(np.sqrt(np.mean(np.sum((X - X.mean(axis=0)) ** 2, axis=1))))
    return s if s > 0 else 1.0


@dataclass(frozen=True)
class DisplacementTest:
    tolerance: float = 1e-4
    collapsed_step_ratio: float = 1e-2
    phase_tolerance: Optional[float] = None
    stop_at_limit: bool = False
    name = "displacement"

    def init(self) -> float:
        return 0.0          # the largest accepted step size so far

    def update(self, largest: float, info: StepInfo, X: np.ndarray):
        if info.accepted:
            largest = max(largest, info.step_size)
        quiet = (info.accepted and info.displacement <= self.tolerance * spread(X)
                 and info.step_size >= self.collapsed_step_ratio * largest)
        return largest, quiet

    def converged_when_rejected(self, info: StepInfo) -> bool:
        return False


@dataclass(frozen=True)
class StationarityTest:
    """Quiet when the mean of phi_i . r_i is at most ``tolerance``; with ``stall_steps``, also
    when it has not halved in that many steps (a plateau: the step that one particle allows
    is too small for the rest to get anywhere; the outer loop then moves on). A rise by
    more than 4x (a grown penalty) starts the count again. With ``early_tolerance``, inner
    loops whose formulation is not yet at its limit (``StepInfo.final`` False: a penalty
    below its cap) stop at that looser tolerance: their solution is only the next outer
    iteration's start (an inexact augmented Lagrangian)."""

    tolerance: float = 1e-3
    stall_steps: Optional[int] = None
    early_tolerance: Optional[float] = None
    phase_tolerance: Optional[float] = None
    stop_at_limit: bool = False
    name = "stationarity"

    def __post_init__(self):
        if not (np.isfinite(self.tolerance) and self.tolerance > 0):
            raise ValueError(f"`stationarity_tolerance` must be positive and finite, got "
                             f"{self.tolerance}")
        if self.stall_steps is not None and not (isinstance(self.stall_steps, int)
                                                 and self.stall_steps > 0):
            raise ValueError(f"`stall_steps` must be None or a positive int, got "
                             f"{self.stall_steps!r}")
        if self.early_tolerance is not None and not (np.isfinite(self.early_tolerance)
                                                     and self.early_tolerance > 0):
            raise ValueError(f"`early_tolerance` must be None or positive and finite, got "
                             f"{self.early_tolerance!r}")

    def init(self):
        return None if self.stall_steps is None else (np.inf, 0)

    def update(self, state, info: StepInfo, X: np.ndarray):
        tolerance = (self.early_tolerance if self.early_tolerance is not None
                     and not info.final else self.tolerance)
        quiet = bool(info.accepted and info.stationarity <= tolerance)
        if state is None or not np.isfinite(info.stationarity):
            return state, quiet
        reference, since = state
        if info.stationarity < 0.5 * reference or info.stationarity > 4.0 * reference:
            reference, since = info.stationarity, 0
        else:
            since += 1
        return (reference, since), quiet or (info.accepted and since >= self.stall_steps)

    def converged_when_rejected(self, info: StepInfo) -> bool:
        return bool(info.stationarity <= self.tolerance)


@dataclass(frozen=True)
class RelativeStationarityTest:
    """Quiet when the mean of phi_i . r_i has fallen below ``ratio`` times the largest seen.

    Scale-free (no units of U or x), so it suits a default on programs of any scaling: with
    ratio 1e-4 the RMS direction has shrunk a hundredfold from its largest value.
    """

    ratio: float = 1e-4
    phase_tolerance: Optional[float] = None
    stop_at_limit: bool = False
    name = "relative_stationarity"

    def __post_init__(self):
        if not (0 < self.ratio < 1):
            raise ValueError(f"`ratio` must be in (0, 1), got {self.ratio}")

    def init(self) -> float:
        return 0.0

    def update(self, largest: float, info: StepInfo, X: np.ndarray):
        if np.isfinite(info.stationarity):
            largest = max(largest, info.stationarity)
        return largest, bool(info.accepted and info.stationarity <= self.ratio * largest)

    def converged_when_rejected(self, info: StepInfo) -> bool:
        return False


STOPPING_TESTS = {"displacement": DisplacementTest, "stationarity": StationarityTest,
                  "relative_stationarity": RelativeStationarityTest}
