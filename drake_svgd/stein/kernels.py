"""Kernels for the Stein update and the median-heuristic bandwidth rule.

A kernel is any callable ``kernel(X) -> KernelEvaluation`` on particles ``X`` of shape (n, d).
The Stein direction of particle i (paper Eq. stein_update) is

    phi_i = (1/n) sum_j [ k(x_j, x_i) grad log p(x_j) + grad_{x_j} k(x_j, x_i) ]
          = (K @ grad_log_p + repulsion)[i] / n,

so a kernel returns the matrix ``K[i, j] = k(x_j, x_i)`` and the summed kernel gradient
``repulsion[i] = sum_j grad_{x_j} k(x_j, x_i)``. Nothing here touches Drake.

Bandwidth convention (pinned; conventions differ between libraries)::

    k(x, y) = exp(-||x - y||^2 / h),   h = bandwidth_factor * median_{i<j} ||x_i - x_j||^2 / log(n + 1)

which is Liu & Wang's ``med^2 / log n`` with ``n + 1`` so that n = 1 stays finite.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol

import numpy as np
import scipy.sparse

__all__ = [
    "KernelEvaluation",
    "Kernel",
    "RBFKernel",
    "IndependentKernel",
    "median_heuristic",
    "pairwise_squared_distances",
    "stein_direction",
]

# Above this many distinct pairs the median is taken over a fixed, evenly spread subset of
# pairs: the median of 1e5 samples has a relative standard error of about 0.4 %, far below
# anything that changes an SVGD run, and it avoids a partition over all n^2 entries.
MEDIAN_MAX_PAIRS = 100_000


@dataclass(frozen=True)
class KernelEvaluation:
    """Kernel matrix (n, n), summed kernel gradient (n, d) and the bandwidth used."""

    matrix: np.ndarray
    repulsion: np.ndarray
    bandwidth: float


class Kernel(Protocol):
    def __call__(self, X: np.ndarray) -> KernelEvaluation:
        ...


def pairwise_squared_distances(X: np.ndarray) -> np.ndarray:
    """``D[i, j] = ||x_i - x_j||^2`` through one matrix product (no (n, n, d) tensor)."""
    sq = np.einsum("ij,ij->i", X, X)
    D = X @ X.T
    D *= -2.0
    D += sq[:, None]
    D += sq[None, :]
    np.maximum(D, 0.0, out=D)
    np.fill_diagonal(D, 0.0)
    return D


def _pair_sample(D: np.ndarray, max_pairs: int) -> np.ndarray:
    """Off-diagonal entries of the symmetric D: all pairs i<j, or an evenly spread subset."""
    n = D.shape[0]
    num_pairs = n * (n - 1) // 2
    if num_pairs <= max_pairs:
        return D[np.triu_indices(n, k=1)]
    # Pairs (i, i + s mod n) for shifts s in 1..n//2 enumerate every unordered pair once
    # (twice for s = n/2); take evenly spaced shifts so the subset is deterministic.
    num_shifts = max(1, max_pairs // n)
    shifts = np.unique(np.linspace(1, n // 2, num_shifts).astype(int))
    rows = np.arange(n)
    return D[rows[None, :], (rows[None, :] + shifts[:, None]) % n].ravel()


def median_heuristic(D: np.ndarray, factor: float = 1.0,
                     max_pairs: int = MEDIAN_MAX_PAIRS) -> float:
    """Bandwidth ``h = factor * median(D_ij, i<j) / log(n + 1)`` from squared distances.

    Returns 1.0 for a single particle or when all particles coincide (h must stay positive).
    """
    n = D.shape[0]
    if n < 2:
        return 1.0
    pairs = _pair_sample(D, max_pairs)
    k = pairs.size // 2
    med = float(np.partition(pairs, k)[k]) if pairs.size % 2 else float(
        0.5 * np.sum(np.partition(pairs, [k - 1, k])[k - 1:k + 1]))
    if not np.isfinite(med) or med <= 0.0:
        return 1.0
    return factor * med / np.log(n + 1.0)


@dataclass(frozen=True)
class RBFKernel:
    """Gaussian (RBF) kernel with the median-heuristic bandwidth.

    Parameters
    ----------
    bandwidth_factor : float
        Multiplies the median-heuristic bandwidth.
    bandwidth : float, optional
        A fixed bandwidth ``h``; overrides the heuristic.
    """

    bandwidth_factor: float = 1.0
    bandwidth: Optional[float] = None

    def __post_init__(self):
        if not self.bandwidth_factor > 0:
            raise ValueError(f"`bandwidth_factor` must be positive, got {self.bandwidth_factor}")
        if self.bandwidth is not None and not self.bandwidth > 0:
            raise ValueError(f"`bandwidth` must be positive, got {self.bandwidth}")

    def __call__(self, X: np.ndarray) -> KernelEvaluation:
        D = pairwise_squared_distances(X)
        h = self.bandwidth if self.bandwidth is not None else median_heuristic(
            D, self.bandwidth_factor)
        K = np.exp(D * (-1.0 / h), out=D)  # reuse the distance buffer
        # grad_{x_j} k(x_j, x_i) = (2/h) (x_i - x_j) k_ij, summed over j.
        repulsion = (2.0 / h) * (X * K.sum(axis=1)[:, None] - K @ X)
        return KernelEvaluation(matrix=K, repulsion=repulsion, bandwidth=h)


@dataclass(frozen=True)
class IndependentKernel:
    """No interaction: ``K = n I`` and no repulsion, so ``phi_i = grad log p(x_i)``.

    This turns any driver into n independent (constrained) gradient descents with the same
    step rule and formulation; the baseline that shows what the Stein kernel adds.
    """

    def __call__(self, X: np.ndarray) -> KernelEvaluation:
        n = X.shape[0]
        return KernelEvaluation(matrix=scipy.sparse.identity(n, format="csr") * float(n),
                                repulsion=np.zeros_like(X), bandwidth=float("nan"))


def stein_direction(kernel_eval: KernelEvaluation, grad_log_p: np.ndarray) -> np.ndarray:
    """``phi = (K @ grad_log_p + repulsion) / n`` (paper Eq. stein_update)."""
    n = grad_log_p.shape[0]
    return (kernel_eval.matrix @ grad_log_p + kernel_eval.repulsion) / n
