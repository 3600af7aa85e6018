"""The paper's 2D example (Nocedal & Wright): f = x1 + x2 on the disk x1^2 + x2^2 <= 2.

The paper states neither alpha nor the box; we use alpha = 1 and the box [-2, 2]^2 (its
figures' axes), and say so wherever results are reported. The exact target is
p(x) ∝ exp(-alpha (x1 + x2)) on the disk, sampled independently by rejection.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Toy2dProblem", "make_toy_2d_problem", "rejection_sample", "log_density"]

RADIUS_SQUARED = 2.0
BOX = 2.0


@dataclass(frozen=True)
class Toy2dProblem:
    prog: object          # pydrake MathematicalProgram
    x: np.ndarray         # (2,) decision variables
    alpha: float


def make_toy_2d_problem(alpha: float = 1.0) -> Toy2dProblem:
    """The program exactly as a Drake user writes it: one cost, one constraint, one box."""
    from pydrake.solvers import MathematicalProgram
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddCost(x[0] + x[1])
    prog.AddConstraint(x[0] ** 2 + x[1] ** 2 <= RADIUS_SQUARED)
    prog.AddBoundingBoxConstraint(-BOX, BOX, x)
    return Toy2dProblem(prog=prog, x=x, alpha=alpha)


def log_density(X: np.ndarray, alpha: float = 1.0) -> np.ndarray:
    """Unnormalised log p: -alpha (x1 + x2) inside the disk, -inf outside."""
    inside = np.sum(X * X, axis=-1) <= RADIUS_SQUARED
    return np.where(inside, -alpha * X.sum(axis=-1), -np.inf)


def rejection_sample(num_samples: int, rng: np.random.Generator,
                     alpha: float = 1.0) -> np.ndarray:
    """Exact samples: uniform proposals in the disk's bounding square, accepted with
    probability exp(-alpha (x1 + x2) - alpha * 2), 2 = -min f on the disk (at (-1, -1))."""
    out, have = [], 0
    r = np.sqrt(RADIUS_SQUARED)
    while have < num_samples:
        X = rng.uniform(-r, r, size=(4 * num_samples, 2))
        X = X[np.sum(X * X, axis=1) <= RADIUS_SQUARED]
        keep = rng.uniform(size=len(X)) < np.exp(-alpha * (X.sum(axis=1) + 2.0))
        out.append(X[keep])
        have += int(keep.sum())
    return np.concatenate(out)[:num_samples]
