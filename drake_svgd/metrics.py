"""Scores of a particle set: EMD to exact samples (POT), its noise floor, feasibility, diversity."""
from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["emd", "mean_emd", "noise_floor", "feasible_fraction"]


def emd(A: np.ndarray, B: np.ndarray) -> float:
    """Earth mover's distance with Euclidean ground cost and uniform weights (POT ``emd2``)."""
    import ot
    M = ot.dist(np.asarray(A, float), np.asarray(B, float), metric="euclidean")
    a = np.full(len(A), 1.0 / len(A))
    b = np.full(len(B), 1.0 / len(B))
    return float(ot.emd2(a, b, M, numItermax=2_000_000))


def mean_emd(particles: np.ndarray, references: Sequence[np.ndarray]) -> float:
    """EMD averaged over several independent exact sets (one set moves it by about +-0.02)."""
    return float(np.mean([emd(particles, ref) for ref in references]))


def noise_floor(references: Sequence[np.ndarray]) -> float:
    """Mean EMD between distinct pairs of independent exact sets: what a perfect sampler
    of the same size scores against an exact set, up to the particles' own variance."""
    pairs = [emd(references[i], references[j]) for i in range(len(references))
             for j in range(i + 1, len(references))]
    if not pairs:
        raise ValueError("`references` needs at least two independent sets")
    return float(np.mean(pairs))


def feasible_fraction(violations: np.ndarray, tolerance: float = 1e-6) -> float:
    return float(np.mean(np.asarray(violations) <= tolerance))
