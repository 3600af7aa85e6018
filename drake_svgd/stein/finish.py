"""Moves of the particles before and after SVGD: restoration, re-seeding, user projections.

Each part is ``part(problem, X, tolerance, rng) -> (X_new, report)``; a part never moves a
particle that is already feasible (violation <= tolerance), so on a feasible set it is the
identity and cannot bias the distribution SVGD built. Reports are plain dicts; the result
carries them in order.

* :class:`Restore`: damped Gauss-Newton steps onto the constraint set (``restoration``),
  one batched solve per iteration; reports how many particles it moved and how far.
* :class:`Reseed`: a particle still infeasible (a basin of the violation with no feasible
  point near it) restarts from a random feasible particle plus a small jitter of the
  particles' own scale, and is restored again; the SVGD repulsion then moves it away from
  its parent. Used at the start, where no particle is a sample yet.
* :class:`Project`: a user's closed-form projection ``fn(X) -> X`` (e.g. a pose upright on
  a table), applied to the infeasible particles only.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from .problem import BatchedProblem, max_violation
from .restoration import restore_feasibility

__all__ = ["Restore", "Reflect", "Reseed", "FeasibleStart", "Project", "InteriorStart",
           "violations_of", "apply_all", "with_alpha"]


def violations_of(problem: BatchedProblem, X: np.ndarray) -> np.ndarray:
    """Per-particle max violation (n,), non-finite evaluations counted as infinite.

    A particle whose cost is not finite counts as infinitely violating too, whatever its
    constraints say: no part after this one (SVGD, the moves, the verdict) can use it, so
    the parts that repair infeasible particles (``Reseed``) take it up.
    """
    with np.errstate(invalid="ignore", over="ignore"):
        E = problem.evaluate(X, gradients=False)
        v = max_violation(E, X, problem.lower, problem.upper)
    return np.where(np.isfinite(v) & np.isfinite(E.cost), v, np.inf)


@dataclass(frozen=True)
class Restore:
    """Gauss-Newton restoration of the infeasible particles."""

    max_iterations: int = 50
    name = "restore"

    def __call__(self, problem, X, tolerance, rng=None):
        before = violations_of(problem, X)
        todo = before > tolerance
        if not todo.any():
            return X, {"name": self.name, "num_restored": 0, "num_infeasible": 0,
                       "max_displacement": 0.0, "median_displacement": 0.0}
        X_new, info = restore_feasibility(problem, X, tolerance=tolerance,
                                          max_iterations=self.max_iterations)
        # restore_feasibility returns feasible rows bit for bit and reports where each
        # particle ended: no second evaluation here.
        moved = info.displacement[todo]
        return X_new, {"name": self.name, "num_restored": int(todo.sum()),
                       "num_infeasible": int(np.sum(~info.feasible)),
                       "iterations": int(info.iterations),
                       "max_displacement": float(moved.max()),
                       "median_displacement": float(np.median(moved)),
                       "max_violation": float(info.max_violation)}


@dataclass(frozen=True)
class Reflect:
    """Restoration that mirrors an inequality violation inside: a particle outside by v
    is aimed at g <= -v, so a start drawn across a boundary keeps its spread instead of
    piling onto the boundary (equalities are restored as by :class:`Restore`)."""

    max_iterations: int = 100
    name = "reflect"

    def __call__(self, problem, X, tolerance, rng=None):
        with np.errstate(invalid="ignore", over="ignore"):
            E = problem.evaluate(X, gradients=False)
        before = violations_of(problem, X)
        todo = before > tolerance
        report = {"name": self.name, "num_restored": int(todo.sum())}
        if not todo.any():
            return X, {**report, "num_infeasible": 0, "max_displacement": 0.0}
        g = E.inequalities
        margin = (np.nan_to_num(np.maximum(g, 0.0), nan=0.0, posinf=0.0).max(axis=1, initial=0.0)
                  if g.shape[1] else np.zeros(X.shape[0]))
        X_new, _ = restore_feasibility(problem, X, tolerance=tolerance,
                                       margin=np.where(todo, margin, 0.0),
                                       max_iterations=self.max_iterations)
        X_new[~todo] = X[~todo]
        moved = np.linalg.norm(X_new - X, axis=1)[todo]
        after = violations_of(problem, X_new)
        return X_new, {**report, "num_infeasible": int(np.sum(after > tolerance)),
                       "max_displacement": float(moved.max()),
                       "median_displacement": float(np.median(moved))}


@dataclass(frozen=True)
class Reseed:
    """Restart hopeless particles from feasible ones (see the module docstring)."""

    restore: Restore = Restore()
    jitter: float = 0.05      # times the RMS spread of the feasible particles, per coordinate
    rounds: int = 3
    name = "reseed"

    def __call__(self, problem, X, tolerance, rng=None):
        rng = rng if rng is not None else np.random.default_rng(0)
        X = np.array(X, dtype=float)
        v = violations_of(problem, X)
        bad = v > tolerance
        num_reseeded = int(bad.sum())
        rounds = 0
        while bad.any() and (~bad).any() and rounds < self.rounds:
            rounds += 1
            good = np.flatnonzero(~bad)
            parents = rng.choice(good, size=int(bad.sum()))
            scale = self.jitter * np.std(X[good], axis=0) if good.size > 1 else \
                self.jitter * (1.0 + np.abs(X[good[0]]))
            trial = X[parents] + scale * rng.standard_normal((parents.size, X.shape[1]))
            trial = np.clip(trial, problem.lower, problem.upper)
            trial, _ = self.restore(problem, trial, tolerance, rng)
            X[bad] = trial
            v = violations_of(problem, X)
            bad = v > tolerance
        return X, {"name": self.name, "num_reseeded": num_reseeded, "rounds": rounds,
                   "num_infeasible": int(bad.sum())}


@dataclass(frozen=True)
class FeasibleStart:
    """Restore, then re-seed the failures, when fewer than ``fraction`` of the initial
    particles are feasible; otherwise leave them.

    Where some particles already sit in the feasible set, SVGD finds the rest of it from
    them, and a projection would only pile the others onto its boundary; where (almost)
    none does (every point of an equality set, a small task-space target), SVGD has
    nothing to find it from and the particles start on it instead.
    """

    fraction: float = 0.25
    restore: Restore = Restore(max_iterations=100)
    reseed: Reseed = Reseed()
    name = "feasible_start"

    def __call__(self, problem, X, tolerance, rng=None):
        feasible = float(np.mean(violations_of(problem, X) <= tolerance))
        if feasible >= self.fraction:
            return X, {"name": self.name, "feasible_fraction": feasible, "acted": False}
        X, restored = self.restore(problem, X, tolerance, rng)
        X, reseeded = self.reseed(problem, X, tolerance, rng)
        return X, {"name": self.name, "feasible_fraction": feasible, "acted": True,
                   "num_restored": restored["num_restored"],
                   "num_reseeded": reseeded["num_reseeded"],
                   "num_infeasible": reseeded["num_infeasible"],
                   "max_displacement": restored.get("max_displacement", 0.0)}


@dataclass(frozen=True)
class Project:
    """A user's projection ``fn(X) -> X`` onto (part of) the feasible set."""

    fn: Callable[[np.ndarray], np.ndarray]
    name = "project"

    def __call__(self, problem, X, tolerance, rng=None):
        todo = violations_of(problem, X) > tolerance
        X_new = np.array(X, dtype=float)
        if todo.any():
            projected = np.asarray(self.fn(X_new[todo]), dtype=float)
            if projected.shape != X_new[todo].shape:
                raise ValueError(f"Project: `fn` must return an array of the shape it is "
                                 f"given, {X_new[todo].shape}; got {projected.shape}")
            # A row the projection sends to a non-finite point stays where it was.
            finite = np.isfinite(projected).all(axis=1)
            X_new[np.flatnonzero(todo)[finite]] = projected[finite]
        moved = np.linalg.norm(X_new - X, axis=1)[todo]
        return X_new, {"name": self.name, "num_projected": int(todo.sum()),
                       "max_displacement": float(moved.max(initial=0.0)),
                       "num_infeasible": int(np.sum(violations_of(problem, X_new)
                                                    > tolerance))}


def apply_all(parts, problem, X, tolerance, rng: Optional[np.random.Generator]):
    """Apply ``parts`` in order; the reports in a list."""
    reports = []
    for part in parts:
        X, report = part(problem, X, tolerance, rng)
        reports.append(report)
    return X, reports


@dataclass(frozen=True)
class InteriorStart:
    """Move particles outside the inequalities strictly inside (a log barrier's start).

    Aims well inside: a particle at g = -margin starts with barrier slope mu / margin, and
    the one shared step size is set by the stiffest particle.
    """

    name = "interior_start"

    def __call__(self, problem, X, tolerance, rng=None):
        if problem.num_inequalities == 0:
            return X, {"name": self.name, "num_moved": 0}
        g = problem.evaluate(X, gradients=False).inequalities
        outside = (g >= 0).any(axis=1)
        if not outside.any():
            return X, {"name": self.name, "num_moved": 0}
        scale = max(1e-3, 0.1 * float(np.median(np.abs(g))))
        X_new, info = restore_feasibility(problem, X, tolerance=0.5 * scale, margin=scale)
        g_new = problem.evaluate(X_new, gradients=False).inequalities
        if (g_new >= 0).any():
            bad = np.unique(np.argwhere(g_new >= 0)[:, 0])
            raise ValueError(f"interior start failed: {bad.size} particles (e.g. "
                             f"{bad[:5].tolist()}) are still not strictly inside the "
                             "inequalities")
        return X_new, {"name": self.name, "num_moved": int(outside.sum()),
                       "num_infeasible": int(info.num_infeasible)}


def with_alpha(parts, alpha: float) -> tuple:
    """Parts that move toward the target (``alpha=None``) get the run's alpha."""
    return tuple(dataclasses.replace(p, alpha=alpha)
                 if dataclasses.is_dataclass(p) and getattr(p, "alpha", 0.0) is None else p
                 for p in parts)
