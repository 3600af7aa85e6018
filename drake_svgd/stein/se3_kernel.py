"""A kernel on poses for the Stein update, and the SO(3) maps it needs (pure numpy).

Particles are poses ``x = [p, r]`` with position ``p`` (3) and scaled axis-angle ``r`` (3),
``R(r) = Exp(r)``. The paper (Sec. V-C) uses ``k(i, j) = exp(-||log(T_i^T T_j)||_W^2 / h)`` so
that the kernel compares rotation matrices rather than Euler angles. This module uses the
**SO(3) x R^3 split** of that distance, not the full SE(3) log:

    D^2(x_i, x_j) = w_rot * ||Log(R_i^T R_j)||^2 + w_trans * ||p_j - p_i||^2

Why the split: its gradient is closed-form and cheap (``grad_{r_j} ||Log(R_i^T R_j)||^2 =
2 J_r(r_j)^T Log(R_i^T R_j)``, because ``w^T J_r^{-1}(w) = w^T``), whereas the SE(3) log couples
translation through ``V(w)^{-1}`` whose derivative is long and error-prone. The split is still
exactly invariant to a common left transform ``T_i -> T_0 T_i`` of all particles (``R_i^T R_j``
and ``||p_j - p_i||`` are unchanged), symmetric, and zero only for identical poses. It is not
right-invariant (neither is the SE(3) version with a diagonal ``W``).

The rotation term is non-smooth on the cut locus (geodesic angle pi); there the gradient takes
one of the two equal-norm logs. This module must not import pydrake: the Stein core uses it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = [
    "KernelEvaluation",
    "SE3Kernel",
    "skew",
    "rotation_from_axis_angle",
    "left_jacobian",
    "right_jacobian",
    "log_rotation",
    "quaternion_from_axis_angle",
    "pair_logs",
    "median_bandwidth",
]

# Below this angle the trigonometric ratios use their Taylor series (terms up to theta^6, so the
# truncation error is < 1e-16 relative); above it the closed forms lose < 1e-12 to cancellation.
_SMALL_ANGLE = 0.05
# Above this geodesic angle the log takes its axis from the symmetric part of R (the skew part
# vanishes at pi and the usual formula divides by sin(theta)).
_NEAR_PI = 2.5


@dataclass(frozen=True)
class KernelEvaluation:
    """Kernel matrix and repulsive term at ``n`` particles (same protocol as ``kernels.py``).

    Attributes
    ----------
    matrix : (n, n) array
        ``K[i, j] = k(x_j, x_i)``.
    repulsion : (n, d) array
        Row ``i`` is ``sum_j grad_{x_j} k(x_j, x_i)``.
    bandwidth : float
        The ``h`` used.
    """

    matrix: np.ndarray
    repulsion: np.ndarray
    bandwidth: float


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[v]_x`` of shape (..., 3, 3) for ``v`` of shape (..., 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def _trig_coefficients(theta: np.ndarray):
    """``A = sin t / t``, ``B = (1 - cos t) / t^2``, ``C = (t - sin t) / t^3``, safe at t = 0."""
    t2 = theta * theta
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1 - t2 / 6 + t2**2 / 120 - t2**3 / 5040, np.sin(safe) / safe)
    b = np.where(small, 0.5 - t2 / 24 + t2**2 / 720 - t2**3 / 40320,
                 (1 - np.cos(safe)) / safe**2)
    c = np.where(small, 1 / 6 - t2 / 120 + t2**2 / 5040 - t2**3 / 362880,
                 (safe - np.sin(safe)) / safe**3)
    return a, b, c


def _check_vectors(r: np.ndarray, name: str) -> np.ndarray:
    r = np.asarray(r, dtype=float)
    if r.ndim < 1 or r.shape[-1] != 3:
        raise ValueError(f"`{name}` must have shape (..., 3); received shape {r.shape}")
    return r


def rotation_from_axis_angle(r: np.ndarray) -> np.ndarray:
    """Rodrigues' formula ``Exp(r) = I + A [r]_x + B [r]_x^2``, shape (..., 3) -> (..., 3, 3)."""
    r = _check_vectors(r, "r")
    a, b, _ = _trig_coefficients(np.linalg.norm(r, axis=-1))
    K = skew(r)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def left_jacobian(r: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): ``Exp(r + d) ~= Exp(J_l(r) d) Exp(r)``, shape (..., 3, 3).

    ``J_l = I + B [r]_x + C [r]_x^2``; the right Jacobian is its transpose.
    """
    r = _check_vectors(r, "r")
    _, b, c = _trig_coefficients(np.linalg.norm(r, axis=-1))
    K = skew(r)
    return np.eye(3) + b[..., None, None] * K + c[..., None, None] * (K @ K)


def right_jacobian(r: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3): ``Exp(r + d) ~= Exp(r) Exp(J_r(r) d)``; ``J_r = J_l^T``."""
    return np.swapaxes(left_jacobian(r), -1, -2)


def log_rotation(R: np.ndarray) -> np.ndarray:
    """SO(3) log, (..., 3, 3) -> (..., 3), with angle in [0, pi]; robust near 0 and pi."""
    R = np.asarray(R, dtype=float)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"`R` must have shape (..., 3, 3); received shape {R.shape}")
    vee = np.stack([R[..., 2, 1] - R[..., 1, 2],
                    R[..., 0, 2] - R[..., 2, 0],
                    R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    cos_t = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(0.5 * np.linalg.norm(vee, axis=-1), cos_t)
    a, _, _ = _trig_coefficients(theta)
    near_pi = theta > _NEAR_PI
    a_safe = np.where(near_pi, 1.0, a)
    omega = vee / (2.0 * a_safe[..., None])
    if np.any(near_pi):
        Rp = R[near_pi]
        cp = cos_t[near_pi]
        # (R + R^T)/2 - cos(t) I = (1 - cos t) a a^T: take the best-conditioned column.
        S = 0.5 * (Rp + np.swapaxes(Rp, -1, -2)) - cp[:, None, None] * np.eye(3)
        diag = np.clip(np.diagonal(S, axis1=-2, axis2=-1), 0.0, None)
        k = np.argmax(diag, axis=-1)
        m = np.arange(Rp.shape[0])
        axis = S[m, :, k] / np.sqrt(diag[m, k])[:, None]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        sign = np.where(np.einsum("ma,ma->m", axis, vee[near_pi]) < 0.0, -1.0, 1.0)
        omega[near_pi] = (sign * theta[near_pi])[:, None] * axis
    return omega


def quaternion_from_axis_angle(r: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(w, x, y, z)`` of scaled axis-angles, (..., 3) -> (..., 4)."""
    r = _check_vectors(r, "r")
    theta = np.linalg.norm(r, axis=-1)
    small = theta < _SMALL_ANGLE
    t2 = theta * theta
    safe = np.where(small, 1.0, theta)
    # sin(t/2)/t: Taylor terms to t^6 below the threshold (error < 1e-16 relative).
    factor = np.where(small, 0.5 - t2 / 48 + t2**2 / 3840 - t2**3 / 645120,
                      np.sin(0.5 * safe) / safe)
    return np.concatenate([np.cos(0.5 * theta)[..., None], factor[..., None] * r], axis=-1)


def pair_logs(r: np.ndarray) -> np.ndarray:
    """``Log(R_i^T R_j)`` for all pairs of scaled axis-angles ``r`` (n, 3) -> (n, n, 3).

    Through unit quaternions: ``q_i^* q_j = (w_i w_j + v_i . v_j, w_i v_j - w_j v_i - v_i x
    v_j)`` is an (n, 4) x (4, n) product and a few outer products, instead of n^2 3x3
    products and the SO(3) log's branches (measured ~3x faster at n = 300, see
    ``bench/bench_pose_estimation.py``). The sign of the pair quaternion is chosen so the
    angle is in [0, pi]; at exactly pi either of the two equal-norm logs is returned.
    """
    r = _check_vectors(r, "r")
    if r.ndim != 2:
        raise ValueError(f"`r` must have shape (n, 3); received shape {r.shape}")
    q = quaternion_from_axis_angle(r)
    w, v = q[:, 0], q[:, 1:]
    scalar = np.outer(w, w) + v @ v.T
    vec = (w[:, None, None] * v[None, :, :] - w[None, :, None] * v[:, None, :]
           - np.cross(v[:, None, :], v[None, :, :]))
    sign = np.where(scalar < 0.0, -1.0, 1.0)
    scalar = scalar * sign
    vec *= sign[..., None]
    s = np.linalg.norm(vec, axis=-1)
    theta = 2.0 * np.arctan2(s, scalar)
    # theta / s -> 2 / scalar as s -> 0 (scalar -> 1 there: it is cos(theta / 2) >= 0).
    small = s < 1e-8
    ratio = np.where(small, 2.0 / np.maximum(scalar, 1e-300), theta / np.where(small, 1.0, s))
    return ratio[..., None] * vec


def median_bandwidth(squared_distances: np.ndarray, factor: float = 1.0) -> float:
    """Median heuristic ``h = factor * median_{i<j} D^2_ij / log(n + 1)``.

    Uses the strictly upper triangle (distinct pairs). Returns 1.0 for ``n = 1`` or when all
    particles coincide, so the kernel stays defined.
    """
    D2 = np.asarray(squared_distances, dtype=float)
    if D2.ndim != 2 or D2.shape[0] != D2.shape[1]:
        raise ValueError(f"`squared_distances` must be square (n, n); received {D2.shape}")
    n = D2.shape[0]
    if n < 2:
        return 1.0
    med = float(np.median(D2[np.triu_indices(n, k=1)]))
    h = factor * med / np.log(n + 1.0)
    return h if h > 0.0 else 1.0


class SE3Kernel:
    """Pose kernel ``k(x_i, x_j) = exp(-D^2(x_i, x_j) / h)`` with the SO(3) x R^3 distance.

    Parameters
    ----------
    rotation_weight : float
        ``w_rot`` on the squared geodesic angle (rad^2).
    translation_weight : float
        ``w_trans`` on the squared position distance (m^-2 when positions are in metres). The
        default 100 makes 0.1 m count like 1 rad, the scale of the pose experiment.
    bandwidth_factor : float
        Multiplies the median heuristic (see :func:`median_bandwidth`).
    bandwidth : float, optional
        A fixed ``h``; overrides the median heuristic.
    """

    def __init__(self, rotation_weight: float = 1.0, translation_weight: float = 100.0,
                 bandwidth_factor: float = 1.0, bandwidth: Optional[float] = None):
        for name, value in (("rotation_weight", rotation_weight),
                            ("translation_weight", translation_weight),
                            ("bandwidth_factor", bandwidth_factor)):
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"`{name}` must be positive and finite; received {value!r}")
        if bandwidth is not None and (not np.isfinite(bandwidth) or bandwidth <= 0.0):
            raise ValueError(f"`bandwidth` must be positive and finite or None; "
                             f"received {bandwidth!r}")
        self.rotation_weight = float(rotation_weight)
        self.translation_weight = float(translation_weight)
        self.bandwidth_factor = float(bandwidth_factor)
        self.bandwidth = None if bandwidth is None else float(bandwidth)

    def squared_distances(self, X: np.ndarray):
        """Pairwise ``D^2`` (n, n), plus the pair logs ``Log(R_i^T R_j)`` (n, n, 3)."""
        X = self._check(X)
        p = X[:, :3]
        omega = pair_logs(X[:, 3:])
        dp = p[None, :, :] - p[:, None, :]
        D2 = (self.rotation_weight * np.einsum("ija,ija->ij", omega, omega)
              + self.translation_weight * np.einsum("ija,ija->ij", dp, dp))
        return D2, omega

    def __call__(self, X: np.ndarray) -> KernelEvaluation:
        """Kernel matrix and repulsion at particles ``X`` (n, 6) = ``[p, axis-angle]``."""
        X = self._check(X)
        n = X.shape[0]
        D2, omega = self.squared_distances(X)
        h = self.bandwidth if self.bandwidth is not None else median_bandwidth(
            D2, self.bandwidth_factor)
        K = np.exp(-D2 / h)
        # grad_{x_j} k(x_j, x_i) = -(K_ij / h) grad_{x_j} D^2 with
        #   grad_{p_j} D^2 = 2 w_trans (p_j - p_i),  grad_{r_j} D^2 = 2 w_rot J_r(r_j)^T omega_ij.
        p = X[:, :3]
        rep_p = -(2.0 * self.translation_weight / h) * (K @ p - K.sum(axis=1)[:, None] * p)
        Jr = right_jacobian(X[:, 3:])
        rep_r = -(2.0 * self.rotation_weight / h) * np.einsum("ij,jba,ijb->ia", K, Jr, omega)
        repulsion = np.concatenate([rep_p, rep_r], axis=1)
        if n == 1:
            repulsion = np.zeros_like(X)
        return KernelEvaluation(matrix=K, repulsion=repulsion, bandwidth=float(h))

    @staticmethod
    def _check(X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != 6 or X.shape[0] < 1:
            raise ValueError("SE3Kernel expects particles of shape (n, 6) = [p, axis-angle] "
                             f"with n >= 1; received shape {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("SE3Kernel received non-finite particle coordinates")
        return X
