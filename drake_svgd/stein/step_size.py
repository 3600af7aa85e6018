"""Step rules: how far all particles move along the Stein direction in one step.

A step rule is a pure object: ``init(X) -> state`` and
``step(state, X, phi, objective, slope, phi_norm_sq) -> (X_new, trial, state, info)`` where

* ``phi`` (n, d) is the update direction (Stein direction plus, in the Q method, -grad L);
* ``objective(X_trial) -> (per_particle (n,), payload)`` evaluates the line-search objective
  sum_j [-log p(z_j) + L(z_j)] per particle at projected trial particles, with the trial's
  evaluation as payload;
* ``slope`` (n,): grad Phi_j . phi_j, the directional derivative of each particle's term at 0
  (a float, the sum, is accepted by the shared rule);
* ``phi_norm_sq`` (n,): |phi_j|^2 in the step's metric (likewise).

Like an optax update, the step returns the accepted trial's payload next to the new
particles (None for rules that evaluate nothing), so the driver never evaluates an accepted
point again when the payload already holds what the next step needs. Its rows describe the
particles that moved; a particle the rule kept in place keeps its own evaluation.

A trial point where a particle's objective is not finite is that particle's fault: the
shared rule keeps it where it is and tests the others; the per-particle rule shrinks its
step.

Acceptance rule of the backtracking line search (docs/design.md gives the measurements): the
objective Phi leaves out the repulsive term, so phi is often not a descent direction of Phi
(``slope > 0`` once particles have spread), and an Armijo test then rejects every step
until the step is vanishingly small. We accept a step when

    Phi(eps) - Phi(0) - eps * slope <= 1/2 * eps * |phi|^2,

i.e. when the observed curvature along phi is at most 1/eps (the descent lemma for an
L-smooth objective with eps <= 1/L). For plain gradient descent (phi = -grad Phi) this is
exactly Armijo with c = 1/2; for a Stein direction it bounds the step by the stiffness of
the target, not by the sign of the repulsion, so it never stalls at tiny steps.
``acceptance="armijo"`` keeps the plain sufficient-decrease test for comparison.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .problem import stack_rows
from .registry import build_named
from .stopping import spread

__all__ = ["BacktrackingLineSearch", "PerParticleLineSearch", "FixedStep", "Adam", "STEP_RULES",
           "make_step_rule", "StepInfo"]


def _sizes_within(phi: np.ndarray, reach) -> np.ndarray:
    """(n,) the largest size at which each particle moves at most ``reach`` along ``phi``."""
    speed = np.sqrt(np.sum(phi * phi, axis=1))
    with np.errstate(divide="ignore"):
        return np.where(speed > 0, reach / speed, np.inf)


class StepInfo(NamedTuple):
    step_size: float
    num_trials: int
    accepted: bool
    objective_change: float


class LineSearchState(NamedTuple):
    step_size: float


class BacktrackingLineSearch:
    """One shared step size for all particles, found by backtracking.

    Each step starts from the last accepted size times ``growth`` (so the size can recover),
    halves it (``shrink``) until the acceptance test passes, and gives up after
    ``max_trials`` or below ``min_step`` (the particles then stay put and the step counts as
    rejected). A rejected step returns the state it was given: the next step starts again
    from the last accepted size times ``growth``. (Keeping the last trial's size instead left
    every later step at ~``min_step``, where rounding noise rejects it again.)

    ``particle_cap``: each particle moves at most this many times the particles' RMS spread
    s in a trial, so the size is eps_i = min(eps, cap s / |phi_i|) per particle and the test
    sums each particle's terms at its own eps_i. On a flat (linear) cost no curvature
    bounds the step, and a fast particle's move is cut instead of everyone's step. (The
    spread, not the kernel's length scale: with most particles at an optimum the bandwidth
    is theirs, and a particle still far off would crawl.)
    """

    name = "line_search"

    def __init__(self, initial_step: float = 0.1, growth: float = 2.0, shrink: float = 0.5,
                 max_trials: int = 40, min_step: float = 1e-14, max_step: float = 1e6,
                 acceptance: str = "curvature", armijo_c: float = 1e-4,
                 particle_cap: Optional[float] = None):
        if acceptance not in ("curvature", "armijo"):
            raise ValueError(f"`acceptance` must be 'curvature' or 'armijo', got {acceptance!r}")
        if not (0 < shrink < 1 and growth >= 1 and initial_step > 0 and max_trials >= 1):
            raise ValueError("line search needs 0 < shrink < 1, growth >= 1, initial_step > 0, "
                             f"max_trials >= 1; got shrink={shrink}, growth={growth}, "
                             f"initial_step={initial_step}, max_trials={max_trials}")
        self.initial_step = initial_step
        self.growth = growth
        self.shrink = shrink
        self.max_trials = max_trials
        self.min_step = min_step
        self.max_step = max_step
        self.acceptance = acceptance
        self.armijo_c = armijo_c
        if particle_cap is not None and not (np.isfinite(particle_cap) and particle_cap > 0):
            raise ValueError(f"`particle_cap` must be None or positive, got {particle_cap!r}")
        self.particle_cap = particle_cap

    def init(self, X: np.ndarray) -> LineSearchState:
        return LineSearchState(self.initial_step / self.growth)

    def first_trial(self, state: LineSearchState, X: np.ndarray, phi: np.ndarray,
                    max_displacement: Optional[float] = None) -> np.ndarray:
        """(n,) the size each particle's first trial of the next ``step`` takes along
        ``phi`` (the shared size, cut by ``particle_cap``)."""
        eps = np.full(phi.shape[0], min(state.step_size * self.growth, self.max_step))
        limit = self._limit(X, phi)
        return eps if limit is None else np.minimum(eps, limit)

    def capped_trial(self, state: LineSearchState, X: np.ndarray, phi: np.ndarray,
                     max_displacement: Optional[float] = None) -> Optional[np.ndarray]:
        """(n,) the size of each particle's first trial when the rule bounds each
        particle's move (``particle_cap``), else None: where every particle's move is bounded,
        a coordinate that trial pushes through a bound can be sent to the bound instead."""
        if self.particle_cap is None:
            return None
        return self.first_trial(state, X, phi, max_displacement)

    def _limit(self, X: np.ndarray, phi: np.ndarray) -> Optional[np.ndarray]:
        if self.particle_cap is None:
            return None
        return _sizes_within(phi, self.particle_cap * spread(X))

    def _accept(self, change: float, eps: float, slope: float, phi_norm_sq: float) -> bool:
        if not np.isfinite(change):
            return False
        if self.acceptance == "armijo":
            return change <= self.armijo_c * eps * slope
        return change - eps * slope <= 0.5 * eps * phi_norm_sq

    def step(self, state: LineSearchState, X: np.ndarray, phi: np.ndarray,
             objective: Callable[[np.ndarray], Tuple[np.ndarray, Any]], base: np.ndarray,
             slope: float, phi_norm_sq: float, project: Callable[[np.ndarray], np.ndarray],
             max_displacement: Optional[float] = None):
        eps = min(state.step_size * self.growth, self.max_step)
        slopes = np.broadcast_to(np.asarray(slope, float), (X.shape[0],)) \
            if np.ndim(slope) else None
        norms = np.broadcast_to(np.asarray(phi_norm_sq, float), (X.shape[0],)) \
            if np.ndim(phi_norm_sq) else None
        limit = self._limit(X, phi) if slopes is not None and norms is not None else None
        for trial in range(1, self.max_trials + 1):
            if limit is None:
                X_trial = project(X + eps * phi)
            else:
                each = np.minimum(eps, limit)
                X_trial = project(X + each[:, None] * phi)
            values, payload = objective(X_trial)
            # Per-particle differences first: summing before subtracting loses the small
            # changes of a converged run in the rounding of a large total.
            with np.errstate(invalid="ignore"):
                diff = values - base
            finite = np.isfinite(diff)
            total_slope, total_norm = slope, phi_norm_sq
            if limit is not None:
                # The test at eps reads eps * total: each particle's terms at its own size.
                total_slope = float(np.sum((each * slopes / eps)[finite]))
                total_norm = float(np.sum((each * norms / eps)[finite]))
            elif slopes is not None:
                total_slope = float(np.sum(slopes[finite]) if not finite.all() else slopes.sum())
                total_norm = float(np.sum(norms[finite]) if not finite.all() else norms.sum())
            if not finite.all() and slopes is not None and finite.any():
                # A particle whose trial point is not finite stays; the others are tested.
                X_trial = np.where(finite[:, None], X_trial, X)
                diff = np.where(finite, diff, 0.0)
            change = float(np.sum(diff))
            if self._accept(change, eps, total_slope, total_norm):
                return X_trial, payload, LineSearchState(eps), StepInfo(eps, trial, True, change)
            eps *= self.shrink
            if eps < self.min_step:
                break
        return X, None, state, StepInfo(0.0, trial, False, 0.0)


class PerParticleState(NamedTuple):
    step_size: np.ndarray  # (n,)


class PerParticleLineSearch(BacktrackingLineSearch):
    """Backtracking with one step size per particle (Chen & Ghattas' choice, noted in the paper).

    The objective sum_i U_i is separable in the particles (the kernel is not in it), so each
    particle can run the acceptance test on its own U_i with its own eps_i. A stiff particle
    (near a barrier, on a steep penalty) then does not set the step of all the others;
    the direction is still the coupled Stein direction. Trials re-evaluate only the
    particles not yet accepted. The ``objective`` callable must accept a subset: it is
    called as ``objective(X_subset, indices)``. A particle that no trial accepts keeps the
    step size it started the step with (as the shared rule's rejected step). The payload
    is assembled from the rows of each particle's accepted trial.
    """

    name = "per_particle_line_search"
    needs_subset_objective = True

    def init(self, X: np.ndarray) -> PerParticleState:
        return PerParticleState(np.full(X.shape[0], self.initial_step / self.growth))

    def first_trial(self, state: PerParticleState, X: np.ndarray, phi: np.ndarray,
                    max_displacement: Optional[float] = None) -> np.ndarray:
        eps = np.minimum(state.step_size * self.growth, self.max_step)
        if max_displacement is None or not np.isfinite(max_displacement):
            return eps
        # Trust region in the kernel's length scale: the separable objective cannot see the
        # repulsion's stiffness, so a particle on a flat (e.g. linear) cost would otherwise
        # grow its step without bound.
        return np.minimum(eps, _sizes_within(phi, max_displacement))

    def capped_trial(self, state: PerParticleState, X: np.ndarray, phi: np.ndarray,
                     max_displacement: Optional[float] = None) -> np.ndarray:
        """Every particle's move is bounded (its trust radius): :meth:`first_trial`."""
        return self.first_trial(state, X, phi, max_displacement)

    def step(self, state, X, phi, objective, base, slope, phi_norm_sq, project,
             max_displacement=None):
        n = X.shape[0]
        eps = self.first_trial(state, X, phi, max_displacement)
        slopes = np.asarray(slope)          # per-particle slopes (n,)
        norms = np.asarray(phi_norm_sq)     # per-particle |phi_i|^2 (n,)
        accepted = np.zeros(n, dtype=bool)
        X_new = X.copy()
        pending = np.arange(n)
        payloads = []
        trials = 0
        for trials in range(1, self.max_trials + 1):  # noqa: B007  reported after the loop
            X_trial = project(X[pending] + eps[pending, None] * phi[pending])
            values, payload = objective(X_trial, pending)
            with np.errstate(invalid="ignore"):
                change = values - base[pending]
            if self.acceptance == "armijo":
                ok = change <= self.armijo_c * eps[pending] * slopes[pending]
            else:
                ok = change - eps[pending] * slopes[pending] <= 0.5 * eps[pending] * norms[pending]
            ok &= np.isfinite(change)
            done = pending[ok]
            X_new[done] = X_trial[ok]
            accepted[done] = True
            if payload is not None and done.size:
                payloads.append((done, payload.take(ok)))
            eps[pending[~ok]] *= self.shrink
            pending = pending[~ok]
            if pending.size == 0 or np.all(eps[pending] < self.min_step):
                break
        # Rejected particles keep their incoming state, not the last (tiny) trial size.
        eps = np.where(accepted, np.maximum(eps, self.min_step), state.step_size)
        info = StepInfo(float(np.median(eps)), trials, bool(accepted.any()), float("nan"))
        return X_new, stack_rows(n, payloads), PerParticleState(eps), info


class FixedState(NamedTuple):
    step_size: float


class FixedStep:
    """x <- x + eps phi with a constant eps (no objective evaluations for the step)."""

    name = "fixed"

    def __init__(self, step_size: float = 1e-2):
        if not step_size > 0:
            raise ValueError(f"`step_size` must be positive, got {step_size}")
        self.step_size = step_size

    def init(self, X: np.ndarray) -> FixedState:
        return FixedState(self.step_size)

    def capped_trial(self, state, X, phi, max_displacement=None) -> None:
        return None

    def step(self, state, X, phi, objective, base, slope, phi_norm_sq, project,
             max_displacement=None):
        X_new = project(X + state.step_size * phi)
        return X_new, None, state, StepInfo(state.step_size, 0, True, float("nan"))


class AdamState(NamedTuple):
    step_size: float
    m: np.ndarray
    v: np.ndarray
    t: int


class Adam:
    """Adam on the ascent direction phi (Heiden et al. use it), with an optional rate schedule.

    Suits stochastic objectives (e.g. ICP with a fresh point subset per step) where a line
    search on a noisy objective is meaningless. Adam moves every coordinate by about the
    rate whatever the gradient's size, so a constant rate leaves a jitter of that size; the
    schedule ``rate(t) = step_size (final_step_size / step_size) ** clip((t - anneal_start)
    / anneal_steps, 0, 1)`` is the Robbins-Monro remedy (constant when ``final_step_size``
    is None). ``normalisation="particle"`` keeps one second moment per particle instead of
    per coordinate (per-coordinate scaling blows small systematic components up to full
    steps); ``normalisation="block"`` keeps one per particle and block of consecutive
    coordinates (``blocks=(3, 3)``: position and rotation of a pose), so a growing pull on
    one block cannot shrink the others' steps, while the ratios within a block survive.
    ``scale`` is a per-coordinate factor (a diagonal preconditioner).
    """

    name = "adam"

    def __init__(self, step_size: float = 1e-2, beta1: float = 0.9, beta2: float = 0.999,
                 eps: float = 1e-8, final_step_size: Optional[float] = None,
                 anneal_start: int = 0, anneal_steps: int = 1,
                 normalisation: str = "coordinate", scale: Optional[Sequence[float]] = None,
                 blocks: Optional[Sequence[int]] = None):
        final = step_size if final_step_size is None else final_step_size
        for label, value in (("step_size", step_size), ("final_step_size", final)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"`{label}` must be positive and finite; received {value!r}")
        if final > step_size:
            raise ValueError("`final_step_size` must not exceed `step_size`; received "
                             f"{final!r} > {step_size!r}")
        if not (isinstance(anneal_start, (int, np.integer)) and anneal_start >= 0):
            raise ValueError(f"`anneal_start` must be an int >= 0; received {anneal_start!r}")
        if not (isinstance(anneal_steps, (int, np.integer)) and anneal_steps >= 1):
            raise ValueError(f"`anneal_steps` must be an int >= 1; received {anneal_steps!r}")
        if not (0 <= beta1 < 1 and 0 <= beta2 < 1 and eps > 0):
            raise ValueError("Adam needs 0 <= beta1, beta2 < 1 and eps > 0; received "
                             f"beta1={beta1!r}, beta2={beta2!r}, eps={eps!r}")
        if normalisation not in ("coordinate", "particle", "block"):
            raise ValueError("`normalisation` must be 'coordinate' or 'particle', or 'block' "
                             f"with `blocks`; received {normalisation!r}")
        if (normalisation == "block") != (blocks is not None):
            raise ValueError("`blocks` goes with (and only with) normalisation='block'; "
                             f"received normalisation={normalisation!r}, blocks={blocks!r}")
        self.blocks = None
        if blocks is not None:
            self.blocks = tuple(int(b) for b in blocks)
            if not self.blocks or min(self.blocks) < 1:
                raise ValueError(f"`blocks` must be positive sizes; received {blocks!r}")
            starts = np.cumsum((0,) + self.blocks[:-1])
            self._block_slices = [slice(int(a), int(a) + b) for a, b in zip(starts, self.blocks)]
            self._block_of_column = np.repeat(np.arange(len(self.blocks)), self.blocks)
        self.step_size, self.final_step_size = float(step_size), float(final)
        self.anneal_start, self.anneal_steps = int(anneal_start), int(anneal_steps)
        self.beta1, self.beta2, self.eps = beta1, beta2, eps
        self.normalisation = normalisation
        self.scale = None if scale is None else np.asarray(scale, float)
        if self.scale is not None and (self.scale.ndim != 1 or np.any(self.scale <= 0)):
            raise ValueError("`scale` must be a vector of positive per-coordinate factors; "
                             f"received {scale!r}")

    def capped_trial(self, state, X, phi, max_displacement=None) -> None:
        return None

    def rate(self, t: int) -> float:
        """The rate of step ``t`` (1-based)."""
        s = min(max((t - self.anneal_start) / self.anneal_steps, 0.0), 1.0)
        return self.step_size * (self.final_step_size / self.step_size) ** s

    def init(self, X: np.ndarray) -> AdamState:
        if self.scale is not None and self.scale.shape != (X.shape[1],):
            raise ValueError(f"`scale` has {self.scale.size} entries; the particles have "
                             f"{X.shape[1]} coordinates")
        if self.blocks is not None and sum(self.blocks) != X.shape[1]:
            raise ValueError(f"`blocks` {self.blocks} cover {sum(self.blocks)} coordinates; "
                             f"the particles have {X.shape[1]}")
        width = {"coordinate": X.shape[1], "particle": 1,
                 "block": 0 if self.blocks is None else len(self.blocks)}[self.normalisation]
        v = np.zeros((X.shape[0], width))
        return AdamState(self.step_size, np.zeros_like(X), v, 0)

    def step(self, state, X, phi, objective, base, slope, phi_norm_sq, project,
             max_displacement=None):
        t = state.t + 1
        if self.scale is not None and self.normalisation != "coordinate":
            phi = phi * self.scale          # a diagonal preconditioner, then one norm per block
        m = self.beta1 * state.m + (1 - self.beta1) * phi
        square = phi * phi
        if self.normalisation == "particle":
            square = square.mean(axis=1, keepdims=True)
        elif self.normalisation == "block":    # mean square of each block, (n, len(blocks))
            square = np.stack([square[:, block].mean(axis=1) for block in self._block_slices],
                              axis=1)
        v = self.beta2 * state.v + (1 - self.beta2) * square
        m_hat = m / (1 - self.beta1 ** t)
        v_hat = v / (1 - self.beta2 ** t)
        if self.normalisation == "block":
            v_hat = v_hat[:, self._block_of_column]
        rate = self.rate(t)
        move = rate * m_hat / (np.sqrt(v_hat) + self.eps)
        if self.scale is not None and self.normalisation == "coordinate":
            move = move * self.scale        # per-coordinate normalisation cancels a scale of phi
        return (project(X + move), None, AdamState(rate, m, v, t),
                StepInfo(rate, 0, True, float("nan")))


STEP_RULES = {"line_search": BacktrackingLineSearch,
              "per_particle_line_search": PerParticleLineSearch,
              "fixed": FixedStep, "adam": Adam}


def make_step_rule(name_or_object, **parameters):
    """A step rule from its name (see ``STEP_RULES``) or a ready object."""
    return build_named(STEP_RULES, name_or_object, parameters, "step_rule")
