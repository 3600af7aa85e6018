"""Kernels for the Stein update and the median-heuristic bandwidth rule.

A kernel is any callable ``kernel(X) -> KernelEvaluation`` on particles ``X`` of shape (n, d).
The Stein direction of particle i (paper Eq. 8) is

    phi_i = (1/n) sum_j [ k(x_j, x_i) grad log p(x_j) + grad_{x_j} k(x_j, x_i) ]
          = (K @ grad_log_p + repulsion)[i] / n,

so a kernel returns the matrix ``K[i, j] = k(x_j, x_i)`` and the summed kernel gradient
``repulsion[i] = sum_j grad_{x_j} k(x_j, x_i)``. Nothing here touches Drake.

Bandwidth convention (pinned; conventions differ between libraries)::

    k(x, y) = exp(-||x - y||^2 / h),
    h = bandwidth_factor * median_{i<j} ||x_i - x_j||^2 / log(n + 1)

which is Liu & Wang's ``med^2 / log n`` with ``n + 1`` so that n = 1 stays finite.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol

import numpy as np
import scipy.sparse
from scipy.spatial.distance import pdist, squareform

__all__ = [
    "KernelEvaluation",
    "Kernel",
    "RBFKernel",
    "FusedRBFEvaluation",
    "IndependentKernel",
    "median_heuristic",
    "median_heuristic_from_particles",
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

    def apply(self, B: np.ndarray) -> np.ndarray:
        """``matrix @ B`` (n, k) as a dense array (``matrix`` may be sparse)."""
        return np.asarray(self.matrix @ B, dtype=float)

    def block(self, rows: slice, cols: slice) -> np.ndarray:
        """``matrix[rows, cols]`` as a dense array."""
        K = self.matrix[rows][:, cols]
        return np.asarray(K.toarray() if scipy.sparse.issparse(K) else K, dtype=float)


class Kernel(Protocol):
    def __call__(self, X: np.ndarray) -> KernelEvaluation:
        ...


def pairwise_squared_distances(X: np.ndarray) -> np.ndarray:
    """``D[i, j] = ||x_i - x_j||^2`` through one matrix product (no (n, n, d) tensor)."""
    X = X - X.mean(axis=0)  # translation invariant; avoids cancellation far from 0
    sq = np.einsum("ij,ij->i", X, X)
    D = X @ X.T
    D *= -2.0
    D += sq[:, None]
    D += sq[None, :]
    np.maximum(D, 0.0, out=D)
    np.fill_diagonal(D, 0.0)
    return D


def _pair_indices(n: int, max_pairs: int):
    """Index pairs (i, j) for the median: all i < j, or a fixed, evenly spread subset.

    Pairs (i, i + s mod n) for shifts s in 1..n//2 enumerate every unordered pair once
    (twice for s = n/2); evenly spaced shifts keep the subset deterministic.
    """
    if n * (n - 1) // 2 <= max_pairs:
        return np.triu_indices(n, k=1)
    num_shifts = max(1, max_pairs // n)
    shifts = np.unique(np.linspace(1, n // 2, num_shifts).astype(int))
    rows = np.arange(n)
    return (np.broadcast_to(rows, (shifts.size, n)).ravel(),
            ((rows[None, :] + shifts[:, None]) % n).ravel())


def _median(values: np.ndarray) -> float:
    """Median by one selection; for an even count the lower middle is the max below it.

    (``np.partition`` with the two middle indices at once costs several single selections.)
    """
    k = values.size // 2
    part = np.partition(values, k)
    if values.size % 2:
        return float(part[k])
    return float(0.5 * (part[:k].max() + part[k]))


def _bandwidth(med: float, n: int, factor: float) -> float:
    if n < 2 or not np.isfinite(med) or med <= 0.0:
        return 1.0
    return factor * med / np.log(n + 1.0)


def median_heuristic(D: np.ndarray, factor: float = 1.0,
                     max_pairs: int = MEDIAN_MAX_PAIRS) -> float:
    """Bandwidth ``h = factor * median(D_ij, i<j) / log(n + 1)`` from squared distances.

    Returns 1.0 for a single particle or when all particles coincide (h must stay positive).
    """
    n = D.shape[0]
    if n < 2:
        return 1.0
    if n * (n - 1) // 2 <= max_pairs:
        return _bandwidth(_median(squareform(D, force="tovector", checks=False)), n, factor)
    i, j = _pair_indices(n, max_pairs)
    return _bandwidth(_median(D[i, j]), n, factor)


def median_heuristic_from_particles(X: np.ndarray, factor: float = 1.0,
                                    max_pairs: int = MEDIAN_MAX_PAIRS) -> float:
    """The same bandwidth as :func:`median_heuristic`, from the particles directly.

    All pairs' distances (``pdist``, no index arrays) while there are at most ``max_pairs``;
    above, only the sampled pairs', so the bandwidth rule never makes an n x n pass.
    """
    n = X.shape[0]
    if n < 2:
        return 1.0
    if n * (n - 1) // 2 <= max_pairs:
        return _bandwidth(_median(pdist(X, "sqeuclidean")), n, factor)
    # The subset of _pair_indices, one shift at a time: with X stacked twice,
    # x_i - x_{i+s mod n} is one contiguous slice per shift instead of a gather of 1e5 rows.
    num_shifts = max(1, max_pairs // n)
    shifts = np.unique(np.linspace(1, n // 2, num_shifts).astype(int))
    XX = np.concatenate([X, X[:n // 2]])
    values = np.empty((shifts.size, n))
    diff = np.empty_like(X)
    for k, shift in enumerate(shifts):
        np.subtract(X, XX[shift:shift + n], out=diff)
        np.einsum("ij,ij->i", diff, diff, out=values[k])
    return _bandwidth(_median(values.ravel()), n, factor)


def _exp_tiles(X: np.ndarray, h: float, block: int, dtype=np.float64):
    """Yield ``(i0, i1, j0, j1, T)``: the upper-triangle tiles of K = exp(-|x_i - x_j|^2 / h).

    The exponent is formed as (2/h) x_i.x_j - |x_i|^2/h - |x_j|^2/h (X centred) and clamped
    at 0 (rounding can make a tiny distance negative); each tile is exponentiated once.
    ``T`` is a view of one reused buffer: use it before asking for the next tile.
    """
    n, d = X.shape
    # One product gives the whole exponent: [a x_i, s_i, 1] . [x_j, 1, s_j].
    s = np.einsum("ij,ij->i", X, X)
    s *= -1.0 / h
    L = np.empty((n, d + 2), dtype=dtype)
    R = np.empty((n, d + 2), dtype=dtype)
    L[:, :d] = (2.0 / h) * X
    L[:, d] = s
    L[:, d + 1] = 1.0
    R[:, :d] = X
    R[:, d] = 1.0
    R[:, d + 1] = s
    block = max(1, min(block, n))     # small n: one n x n tile, no block^2 buffer
    buf = np.empty(block * block, dtype=dtype)
    for i0 in range(0, n, block):
        i1 = min(i0 + block, n)
        for j0 in range(i0, n, block):
            j1 = min(j0 + block, n)
            T = buf[:(i1 - i0) * (j1 - j0)].reshape(i1 - i0, j1 - j0)
            np.dot(L[i0:i1], R[j0:j1].T, out=T)
            np.minimum(T, 0.0, out=T)
            if i0 == j0:
                np.fill_diagonal(T, 0.0)
            np.exp(T, out=T)
            yield i0, i1, j0, j1, T


def _rbf_tiles(X: np.ndarray, h: float, block: int, dtype=np.float64):
    """K and [K @ X, K.sum(1)] built in cache-sized tiles of the upper triangle (X centred).

    Each tile (:func:`_exp_tiles`) is mirrored, so K is written once and exp runs on half
    the entries. With ``dtype=float32`` the tiles, exp and K are single precision (exp is
    SIMD there); the sums over tiles accumulate in double precision.
    """
    n, d = X.shape
    XA = np.empty((n, d + 1), dtype=dtype)
    XA[:, :d] = X
    XA[:, d] = 1.0
    KXA = np.zeros((n, d + 1))
    K = np.empty((n, n), dtype=dtype)
    for i0, i1, j0, j1, T in _exp_tiles(X, h, block, dtype):
        K[i0:i1, j0:j1] = T
        KXA[i0:i1] += T @ XA[j0:j1]
        if j0 != i0:
            K[j0:j1, i0:i1] = T.T
            KXA[j0:j1] += T.T @ XA[i0:i1]
    return K, KXA


_BLAS_CONTROLLER = []


def _single_threaded_blas():
    """Context limiting BLAS to one thread (threadpoolctl), or a no-op if it is missing.

    Why: the tiles' products are small (block x block x (2d + 1)); OpenBLAS threads them
    once they pass its size threshold, and on a small shared machine the threads' start-up
    and contention cost more than such a product (bench: stein_step). One
    thread per tile is also what the other core's work (a second process, an evaluation
    worker) wants.
    """
    if not _BLAS_CONTROLLER:
        try:
            from threadpoolctl import ThreadpoolController
            _BLAS_CONTROLLER.append(ThreadpoolController())
        except ImportError:  # optional dependency: behave as before
            _BLAS_CONTROLLER.append(None)
    controller = _BLAS_CONTROLLER[0]
    if controller is None:
        import contextlib
        return contextlib.nullcontext()
    return controller.limit(limits=1, user_api="blas")


# OpenBLAS runs a product of at most this many multiply-adds on one thread whatever its
# setting (SMP_THRESHOLD_MIN in its gemm interface; the default cut-off is 4x higher).
_SINGLE_THREAD_PRODUCT = 65_536


def _fused_rbf_pass(X: np.ndarray, h: float, B: np.ndarray, block: int, dtype=np.float64):
    b = min(block, X.shape[0])
    if b * b * max(B.shape[1], X.shape[1]) <= _SINGLE_THREAD_PRODUCT:
        # Small n: the products stay single-threaded anyway, and limiting the thread pool
        # costs more than the whole pass (a few microseconds per call).
        return _fused_rbf_pass_tiles(X, h, B, block, dtype)
    with _single_threaded_blas():
        return _fused_rbf_pass_tiles(X, h, B, block, dtype)


def _fused_rbf_pass_tiles(X: np.ndarray, h: float, B: np.ndarray, block: int,
                          dtype=np.float64):
    """``K @ B`` in one pass over the upper-triangle tiles of K, K never stored (X centred).

    Each tile (:func:`_exp_tiles`) is used twice, ``T @ B_j`` and ``T.T @ B_i``; the memory is
    one tile plus (n, B's width), so a step needs O(n * block) memory, not O(n^2) (let alone
    the n^2 d of a difference tensor). Sums over tiles accumulate in double precision.
    """
    n = X.shape[0]
    Bt = np.ascontiguousarray(B, dtype=dtype)
    out = np.zeros((n, B.shape[1]))
    for i0, i1, j0, j1, T in _exp_tiles(X, h, block, dtype):
        out[i0:i1] += T @ Bt[j0:j1]
        if j0 != i0:
            out[j0:j1] += T.T @ Bt[i0:i1]
    return out


@dataclass(frozen=True, eq=False, repr=False)
class FusedRBFEvaluation(KernelEvaluation):
    """An RBF kernel evaluation that defers the n^2 work until the gradients are known.

    :func:`stein_direction` calls :meth:`direction`, which computes K @ [G, X, 1] (the
    attraction, and the two sums the repulsion is made of) in one pass over the tiles, so
    the kernel matrix is never stored. ``matrix`` and ``repulsion`` are still available
    (computed on first access, ``matrix`` at n^2 memory) for inspection and for code that
    needs them.
    """

    def __init__(self, X: np.ndarray, bandwidth: float, block_size: int, dtype,
                 normalization: str):
        object.__setattr__(self, "bandwidth", float(bandwidth))
        object.__setattr__(self, "_X", X)            # centred particles
        object.__setattr__(self, "_block", int(block_size))
        object.__setattr__(self, "_dtype", np.dtype(dtype))
        object.__setattr__(self, "_normalization", normalization)
        object.__setattr__(self, "_cache", {})

    def _scale(self, mass: np.ndarray) -> Optional[np.ndarray]:
        return None if self._normalization == "n" else self._X.shape[0] / mass

    def direction(self, grad_log_p: np.ndarray) -> np.ndarray:
        """``phi = (K @ grad_log_p + repulsion) / n``, one fused pass."""
        X, h = self._X, self.bandwidth
        n, d = X.shape
        G = np.asarray(grad_log_p, dtype=float)
        k = G.shape[1]
        B = np.empty((n, k + d + 1))
        B[:, :k] = G
        B[:, k:k + d] = X
        B[:, k + d] = 1.0
        R = _fused_rbf_pass(X, h, B, self._block, self._dtype)
        mass = R[:, k + d]
        # grad_{x_j} k(x_j, x_i) = (2/h) (x_i - x_j) k_ij, summed over j; formed in place.
        phi = X * mass[:, None]
        phi -= R[:, k:k + d]
        phi *= 2.0 / h
        phi += R[:, :k]
        scale = self._scale(mass)
        if scale is not None:
            phi *= scale[:, None]
        phi /= n
        return phi

    def apply(self, B: np.ndarray) -> np.ndarray:
        """``matrix @ B`` in one pass over the tiles: the n x n matrix is never stored
        (memory one tile plus B's size). A metric's kernel-averaged blocks (B the (n, d^2)
        per-particle matrices) use it, so no default path holds an n x n array."""
        X, h = self._X, self.bandwidth
        n = X.shape[0]
        B = np.asarray(B, dtype=float).reshape(n, -1)
        if self._normalization == "n":
            return _fused_rbf_pass(X, h, B, self._block, self._dtype)
        R = _fused_rbf_pass(X, h, np.hstack([B, np.ones((n, 1))]), self._block, self._dtype)
        return R[:, :-1] * self._scale(R[:, -1])[:, None]

    def block(self, rows: slice, cols: slice) -> np.ndarray:
        """``matrix[rows, cols]`` computed alone (a row-normalised kernel's scale from one
        pass for the row masses, kept for the next block)."""
        X, h = self._X, self.bandwidth
        L, R = X[rows], X[cols]
        D = np.einsum("ij,ij->i", L, L)[:, None] + np.einsum("ij,ij->i", R, R)[None, :]
        D -= 2.0 * (L @ R.T)
        np.maximum(D, 0.0, out=D)
        K = np.exp(-D / h)
        if self._normalization == "n":
            return K
        scale = self._cache.get("row_scale")
        if scale is None:
            n = X.shape[0]
            scale = self._scale(_fused_rbf_pass(X, h, np.ones((n, 1)), self._block,
                                                self._dtype)[:, 0])
            self._cache["row_scale"] = scale
        return K * scale[rows][:, None]

    @property
    def repulsion(self) -> np.ndarray:
        rep = self._cache.get("repulsion")
        if rep is None:
            X, h = self._X, self.bandwidth
            n, d = X.shape
            R = _fused_rbf_pass(X, h, np.hstack([X, np.ones((n, 1))]), self._block,
                                self._dtype)
            rep = (2.0 / h) * (X * R[:, d:] - R[:, :d])
            scale = self._scale(R[:, d])
            if scale is not None:
                rep *= scale[:, None]
            self._cache["repulsion"] = rep
        return rep

    @property
    def matrix(self) -> np.ndarray:
        K = self._cache.get("matrix")
        if K is None:
            K, KXA = _rbf_tiles(self._X, self.bandwidth, self._block, self._dtype)
            scale = self._scale(KXA[:, self._X.shape[1]])
            if scale is not None:
                K *= scale[:, None].astype(K.dtype)
            self._cache["matrix"] = K
        return K

    def __repr__(self) -> str:
        n, d = self._X.shape
        return (f"FusedRBFEvaluation(n={n}, d={d}, bandwidth={self.bandwidth:.6g}, "
                f"dtype={self._dtype.name}, normalization={self._normalization!r})")


@dataclass(frozen=True)
class RBFKernel:
    """Gaussian (RBF) kernel with the median-heuristic bandwidth.

    Parameters
    ----------
    bandwidth_factor : float
        Multiplies the median-heuristic bandwidth.
    bandwidth : float, optional
        A fixed bandwidth ``h``; overrides the heuristic.
    dtype : {"float64", "float32"}
        Precision of the kernel matrix. float32 makes the n^2 exp faster (SIMD) and changes
        phi only at single-precision rounding, far below anything an SVGD run notices.
    normalization : {"n", "row"}
        ``"n"``: the Stein direction is averaged over n (paper Eq. 8). ``"row"``:
        particle i's direction is divided by its kernel mass sum_j k_ij instead, returned as
        K and repulsion scaled by n / sum_j k_ij. Why: in higher dimensions with few
        particles sum_j k_ij ~ 1, so a particle's own gradient enters with weight 1/n and a
        particle far from the rest crawls; scaling each phi_i by a positive number changes
        its time scale only, not the fixed points (phi_i = 0 for all i). The arm IK
        experiment's p method relies on it (``experiments/arm_ik.py``).
    block_size : int
        Tile size of the kernel matrix build (cache-sized tiles; ``bench/bench_stein_step.py``
        compares sizes).
    fused : bool
        True (default): return a :class:`FusedRBFEvaluation`, so :func:`stein_direction`
        makes one pass over the kernel's tiles and never stores the n x n matrix (memory
        O(n * block_size); ``python -m bench`` compares it with building K). False: build K
        and the repulsion eagerly.
    """

    bandwidth_factor: float = 1.0
    bandwidth: Optional[float] = None
    block_size: int = 192
    dtype: str = "float64"
    normalization: str = "n"
    fused: bool = True

    def __post_init__(self):
        if self.normalization not in ("n", "row"):
            raise ValueError(f"`normalization` must be 'n' or 'row', got {self.normalization!r}")
        if self.dtype not in ("float64", "float32"):
            raise ValueError(f"`dtype` must be 'float64' or 'float32', got {self.dtype!r}")
        if not self.bandwidth_factor > 0:
            raise ValueError(f"`bandwidth_factor` must be positive, got {self.bandwidth_factor}")
        if self.bandwidth is not None and not self.bandwidth > 0:
            raise ValueError(f"`bandwidth` must be positive, got {self.bandwidth}")
        if not (isinstance(self.block_size, int) and self.block_size >= 1):
            raise ValueError(f"`block_size` must be a positive int, got {self.block_size!r}")

    def __call__(self, X: np.ndarray) -> KernelEvaluation:
        X = np.ascontiguousarray(X, dtype=float)
        h = self.bandwidth if self.bandwidth is not None else median_heuristic_from_particles(
            X, self.bandwidth_factor)
        # Distances are translation invariant; centring keeps |x|^2 small so the expansion
        # in the tiles does not cancel away the distances of a tight cluster far from 0.
        # (np.add.reduce / n is X.mean's arithmetic without its Python-level wrapper.)
        X = X - np.add.reduce(X, axis=0) / max(X.shape[0], 1)
        if self.fused:
            return FusedRBFEvaluation(X, h, self.block_size, self.dtype, self.normalization)
        K, KXA = _rbf_tiles(X, h, self.block_size, np.dtype(self.dtype))
        d = X.shape[1]
        # grad_{x_j} k(x_j, x_i) = (2/h) (x_i - x_j) k_ij, summed over j.
        repulsion = (2.0 / h) * (X * KXA[:, d:] - KXA[:, :d])
        if self.normalization == "row":
            scale = X.shape[0] / KXA[:, d]
            K *= scale[:, None].astype(K.dtype)
            repulsion *= scale[:, None]
        return KernelEvaluation(matrix=K, repulsion=repulsion, bandwidth=float(h))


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
    """``phi = (K @ grad_log_p + repulsion) / n`` (paper Eq. 8)."""
    direction = getattr(kernel_eval, "direction", None)
    if direction is not None:
        return direction(grad_log_p)
    n = grad_log_p.shape[0]
    K = kernel_eval.matrix
    dtype = getattr(K, "dtype", np.float64)
    # Multiply in K's precision: mixing would copy a float32 K to float64 first.
    attraction = np.asarray(K @ grad_log_p.astype(dtype, copy=False), dtype=float)
    return (attraction + kernel_eval.repulsion) / n
