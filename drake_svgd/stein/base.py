"""The parts a driver composes, and the two records it passes around.

A run is a loop over :class:`SteinState` (what the next step needs). Every step also returns
a :class:`StepInfo` (what only reports: the history and the result are built from these).
The parts are small objects with the protocols below; ``stein.methods`` names compositions
of them ("Q", "p", "hybrid", and the presets).
"""
from __future__ import annotations

from typing import Any, NamedTuple, Optional, Protocol, Tuple

import numpy as np

from .kernels import KernelEvaluation
from .problem import BatchedProblem, Evaluation

__all__ = ["SteinState", "StepInfo", "Geometry", "Direction", "Preconditioner", "StepRule",
           "StoppingTest", "Observer", "Finisher", "StochasticProblem"]


class SteinState(NamedTuple):
    """What the next step needs.

    ``particles`` live in the particle space x (where SVGD moves); ``points`` = m(x) are the
    same particles in the problem space, where ``evaluation`` (with gradients) was taken.
    """

    particles: np.ndarray
    points: np.ndarray
    evaluation: Evaluation
    params: Any
    step_state: Any
    stop_state: Any
    num_steps: int
    curvature: Any = None     # the preconditioner's state (e.g. secant cost curvature)


class StepInfo(NamedTuple):
    """What one step reports; never read by the next step."""

    step_size: float
    num_trials: int
    accepted: bool
    displacement: float       # RMS over particles of |x_new - x|
    stationarity: float       # mean over particles of phi_i . r_i (see ``stopping``)
    num_moved: int            # particles whose step was accepted
    num_nonfinite: int        # particles held back because a value or gradient was not finite
    max_violation: float      # at the particles the step started from
    final: bool = True        # the formulation's parameters are at their limit (saturated)


class Geometry(NamedTuple):
    """The direction's ingredients at the current particles (particle space).

    ``cost_gradient`` is alpha * grad f (chain rule through the box map applied),
    ``penalty_gradient`` grad L_theta, ``potential_gradient`` grad U = alpha grad f + grad L
    - grad log|det m'|; the Jacobians are those of the residuals in particle space.
    """

    cost_gradient: np.ndarray
    penalty_gradient: np.ndarray
    potential_gradient: np.ndarray
    map_derivative: np.ndarray
    equality_jacobian: np.ndarray
    inequality_jacobian: np.ndarray
    kernel: KernelEvaluation


class Direction(Protocol):
    """phi from the geometry: the Q method (Alg. 1) or the p method (Alg. 2)."""

    name: str
    per_particle_parameters: bool   # Q: one theta per particle; p: one shared theta
    smooths_curvature: bool         # p: every gradient passes through the kernel

    def __call__(self, geometry: Geometry) -> np.ndarray: ...


class Preconditioner(Protocol):
    """phi -> P phi, and the squared norm of the step in the metric the step rule uses;
    ``init``/``observe`` carry what it learns from the particles' steps (None for a metric
    that learns nothing); ``coupled`` when it couples the coordinates (a coordinate held at
    a bound then changes the others' steps)."""

    coupled: bool

    def check(self, num_vars: int) -> None: ...

    def init(self, n: int, d: int) -> Any: ...

    def observe(self, state: Any, s: np.ndarray, y: np.ndarray, moved: np.ndarray) -> Any: ...

    def __call__(self, phi: np.ndarray, geometry: Geometry, context) -> np.ndarray: ...

    def norm_sq(self, phi: np.ndarray, raw: np.ndarray) -> np.ndarray: ...


class StepRule(Protocol):
    """How far the particles move along phi (``stein.step_size``)."""

    def init(self, X: np.ndarray) -> Any: ...

    def capped_trial(self, state: Any, X: np.ndarray, phi: np.ndarray,
                     max_displacement: Optional[float] = None) -> Optional[np.ndarray]: ...

    def step(self, state: Any, X: np.ndarray, phi: np.ndarray, objective, base: np.ndarray,
             slope: np.ndarray, phi_norm_sq: np.ndarray, project,
             max_displacement: Optional[float] = None): ...


class StoppingTest(Protocol):
    """When an inner loop has converged (``update`` says whether a step was quiet), and
    when the run has (``phase_tolerance``, ``stop_at_limit``; see ``stein.stopping``)."""

    phase_tolerance: Optional[float]
    stop_at_limit: bool

    def init(self) -> Any: ...

    def update(self, state: Any, info: StepInfo, X: np.ndarray) -> Tuple[Any, bool]: ...

    def converged_when_rejected(self, info: StepInfo) -> bool: ...


class Observer(Protocol):
    """Sees a run without changing it: ``start`` (True asks for a history entry at step 0),
    ``step`` after every step (``fresh``: the state's evaluation is at its particles),
    ``outer`` with each outer iteration's history entry (it may add to it)."""

    def start(self, state: SteinState) -> bool: ...

    def step(self, state: SteinState, info: StepInfo, fresh: bool) -> None: ...

    def outer(self, state: SteinState, entry: dict) -> None: ...


class Finisher(Protocol):
    """A last move of the particles after SVGD (restoration, a user projection)."""

    name: str

    def __call__(self, problem: BatchedProblem, X: np.ndarray, tolerance: float
                 ) -> Tuple[np.ndarray, Optional[dict]]: ...


class StochasticProblem(Protocol):
    """A problem whose objective is redrawn before each step (e.g. a fresh point subset)."""

    def resample(self, step_index: int) -> None: ...
