"""2D obstacle-avoiding trajectory problem (paper Section V-A) as a pydrake MathematicalProgram.

The decision variables are ``T`` free 2D waypoints; the start and goal are fixed numbers, not
variables. The full path is the ``T + 2`` points ``(start, w_1, ..., w_T, goal)``.

Variable order (used by every array in this module): the flattened vector is
``z = waypoints.reshape(-1) = [x_1, y_1, x_2, y_2, ..., x_T, y_T]``, i.e. ``z[2k]`` and
``z[2k+1]`` are the x and y of waypoint ``k`` (0-based). Particles are rows of ``X`` (n, 2T).

Cost
    ``f(z) = s * sum_{k=1..T} || p_{k-1} - 2 p_k + p_{k+1} ||^2`` over the full path, with
    ``s = 1`` (default, ``dt=None``) or ``s = 1 / dt**4`` (finite-difference acceleration with
    time step ``dt``). It is exactly quadratic and is added as Drake's own ``QuadraticCost``
    ``0.5 z'Qz + b'z + c``; its (constant, banded) Hessian ``Q`` is
    :meth:`TrajectoryProblem.acceleration_hessian`.

Constraints
    For every segment ``[p_s, p_{s+1}]``, ``s = 0..T`` (including start->w_1 and w_T->goal), and
    every circle ``j``: the exact signed distance from the segment to the circle,
    ``|c_j - q| - r_j`` with ``q`` the closest point of the segment to ``c_j`` (parameter
    clamped to [0, 1]), must be ``>= margin``. One binding holds all ``m = (T+1) K`` rows, in
    segment-major order: row ``s * K + j``. Waypoints are boxed to the workspace with a
    ``BoundingBoxConstraint``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple, Union

import numpy as np
from pydrake.autodiffutils import AutoDiffXd
from pydrake.solvers import (
    Binding,
    BoundingBoxConstraint,
    Constraint,
    MathematicalProgram,
    QuadraticCost,
)

__all__ = [
    "TrajectoryProblem",
    "make_trajectory_problem",
    "default_obstacles",
    "segment_circle_clearance",
    "segment_circle_clearance_batch",
]

ArrayLike2 = Union[Sequence[float], np.ndarray]
ObstaclesLike = Union[np.ndarray, Sequence[Sequence[float]], Tuple[np.ndarray, np.ndarray]]

DEFAULT_START = (0.0, 0.0)
DEFAULT_GOAL = (10.0, 0.0)
DEFAULT_MARGIN = 0.1
DEFAULT_WORKSPACE = ((-1.0, -4.0), (11.0, 4.0))


def default_obstacles() -> Tuple[np.ndarray, np.ndarray]:
    """The default field of 7 circles between ``(0, 0)`` and ``(10, 0)``.

    A staggered field (like the paper's figure) straddling the start-goal line: four circles
    cut the straight line, so it is infeasible and every path must choose a side of each,
    and all gaps are several margins wide. The stagger gives several comparably good
    homotopy classes rather than one dominant one (a symmetric layout gives two equal best
    classes and much worse others); docs/measurements.md lists the classes SNOPT finds from
    perturbed starts and their costs.

    Returns
    -------
    centres : (7, 2) array
    radii : (7,) array
    """
    centres = np.array(
        [
            [2.2, 0.4],
            [3.6, -1.3],
            [4.4, 1.6],
            [5.2, -0.2],
            [6.6, 1.3],
            [7.0, -1.6],
            [8.1, 0.2],
        ]
    )
    radii = np.array([0.8, 0.8, 0.7, 0.8, 0.7, 0.8, 0.6])
    return centres, radii


# --------------------------------------------------------------------------------------------
# Signed distance segment <-> circle
# --------------------------------------------------------------------------------------------


def _value(x: object) -> float:
    return x.value() if isinstance(x, AutoDiffXd) else float(x)


def segment_circle_clearance(
    z: np.ndarray,
    start: np.ndarray,
    goal: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
) -> np.ndarray:
    """Per-point signed segment-circle distances, generic over float and AutoDiffXd.

    This is the function Drake's solvers (SNOPT/IPOPT) and AutoDiff call, so it uses only
    scalar arithmetic that ``AutoDiffXd`` supports and branches on *values* (never on
    AutoDiff objects): the closest-point parameter ``t = (c - a).d / d.d`` is replaced by the
    constant 0 or 1 when its value leaves [0, 1], which gives exactly the endpoint-distance
    gradient there. Degenerate cases: a zero-length segment uses ``t = 0``; a segment through
    the centre has distance ``-r`` with zero gradient.

    Parameters
    ----------
    z : (2T,) float or AutoDiffXd array, flattened waypoints (module order).
    start, goal : (2,) floats, fixed endpoints.
    centres : (K, 2), radii : (K,) obstacle circles.

    Returns
    -------
    (m,) array, ``m = (T+1) K``, row ``s*K + j`` = distance(segment s, circle j) - r_j
    (same scalar type as ``z``).
    """
    z = np.asarray(z).reshape(-1)
    if z.size % 2 != 0 or z.size == 0:
        raise ValueError(f"z must have even, positive length 2T; got {z.size}")
    T = z.size // 2
    K = len(radii)
    is_ad = z.dtype == object
    if is_ad:
        if not all(isinstance(v, AutoDiffXd) for v in z):
            raise TypeError(
                "z: segment_circle_clearance supports float or AutoDiffXd entries only "
                "(it branches on values, so symbolic Expressions are not supported)"
            )
        nd = z[0].derivatives().size

        def const(v: float) -> AutoDiffXd:
            return AutoDiffXd(float(v), np.zeros(nd))

        P = np.empty((T + 2, 2), dtype=object)
        P[0] = [const(v) for v in start]
        P[-1] = [const(v) for v in goal]
        P[1:-1] = z.reshape(T, 2)
        out = np.empty(((T + 1) * K,), dtype=object)
        sqrt = lambda v: v.sqrt()  # noqa: E731
        zero = const(0.0)
    else:
        z = z.astype(float)
        P = np.vstack([np.asarray(start, float), z.reshape(T, 2), np.asarray(goal, float)])
        out = np.empty(((T + 1) * K,), dtype=float)
        sqrt = math.sqrt
        zero = 0.0

    for s in range(T + 1):
        ax, ay = P[s]
        dx = P[s + 1][0] - ax
        dy = P[s + 1][1] - ay
        dd = dx * dx + dy * dy
        ddv = _value(dd)
        for j in range(K):
            cx, cy = float(centres[j, 0]), float(centres[j, 1])
            if ddv > 0.0:
                t = ((cx - ax) * dx + (cy - ay) * dy) / dd
                tv = _value(t)
                if tv <= 0.0:
                    qx, qy = ax, ay
                elif tv >= 1.0:
                    qx, qy = P[s + 1][0], P[s + 1][1]
                else:
                    qx, qy = ax + t * dx, ay + t * dy
            else:
                qx, qy = ax, ay
            ex = qx - cx
            ey = qy - cy
            e2 = ex * ex + ey * ey
            dist = sqrt(e2) if _value(e2) > 0.0 else zero * e2
            out[s * K + j] = dist - float(radii[j])
    return out


def segment_circle_clearance_batch(
    Z: np.ndarray,
    start: np.ndarray,
    goal: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
    gradients: bool = True,
) -> Union[Tuple[np.ndarray, np.ndarray], np.ndarray]:
    """Vectorised signed segment-circle distances and Jacobians for all particles at once.

    Same rows and conventions as :func:`segment_circle_clearance`. The Jacobian uses the
    envelope identity: with ``t`` clamped to [0, 1] and ``u = (q - c)/|q - c|``,
    ``d dist / d p_s = (1 - t) u`` and ``d dist / d p_{s+1} = t u`` (the ``dt`` term vanishes
    in the interior because ``(q - c) . d = 0`` there, and ``t`` is constant when clamped).
    Each row touches at most 4 variables; the Jacobian is returned dense.

    Parameters
    ----------
    Z : (n, 2T) particles. gradients : also return the Jacobian.

    Returns
    -------
    values (n, m) and, if ``gradients``, jacobian (n, m, 2T), ``m = (T+1) K``.
    """
    Z = np.asarray(Z, dtype=float)
    if Z.ndim == 1:
        Z = Z[None, :]
    if Z.ndim != 2 or Z.shape[1] % 2 != 0 or Z.shape[1] == 0:
        raise ValueError(f"Z must have shape (n, 2T); got {Z.shape}")
    n, k = Z.shape
    T = k // 2
    K = len(radii)
    P = np.empty((n, T + 2, 2))
    P[:, 0] = start
    P[:, -1] = goal
    P[:, 1:-1] = Z.reshape(n, T, 2)
    A = P[:, :-1, None, :]  # (n, S, 1, 2)
    D = (P[:, 1:] - P[:, :-1])[:, :, None, :]  # (n, S, 1, 2)
    C = np.asarray(centres, float)[None, None, :, :]  # (1, 1, K, 2)
    dd = np.sum(D * D, axis=-1)  # (n, S, 1)
    wd = np.sum((C - A) * D, axis=-1)  # (n, S, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dd > 0.0, wd / np.where(dd > 0.0, dd, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)  # exact 0 / 1 when clamped, matching the per-point branches
    E = A + t[..., None] * D - C  # (n, S, K, 2)
    e2 = np.sum(E * E, axis=-1)
    dist = np.sqrt(e2)
    values = (dist - np.asarray(radii, float)[None, None, :]).reshape(n, -1)
    if not gradients:
        return values
    with np.errstate(divide="ignore", invalid="ignore"):
        U = np.where(e2[..., None] > 0.0, E / np.where(e2 > 0.0, dist, 1.0)[..., None], 0.0)
    S = T + 1
    # Dense Jacobian (n, S, K, T, 2) over the waypoints, written in place. Segment s runs from
    # path point s (waypoint s-1, free for s >= 1) to path point s+1 (waypoint s, s <= T-1).
    # Advanced indices on axes 1 and 3 move to the front: assigned blocks are (S', n, K, 2).
    jac = np.zeros((n, S, K, T, 2))
    s_in = np.arange(1, S)  # segments whose start point is free
    jac[:, s_in, :, s_in - 1, :] = np.moveaxis(((1.0 - t)[..., None] * U)[:, 1:], 1, 0)
    s_out = np.arange(0, S - 1)  # segments whose end point is free
    jac[:, s_out, :, s_out, :] = np.moveaxis((t[..., None] * U)[:, :-1], 1, 0)
    jac = jac.reshape(n, S * K, 2 * T)
    return values, jac


# --------------------------------------------------------------------------------------------
# Problem container
# --------------------------------------------------------------------------------------------


def _acceleration_cost_matrices(
    T: int, start: np.ndarray, goal: np.ndarray, scale: float
) -> Tuple[np.ndarray, np.ndarray, float]:
    """``(Q, b, c)`` of ``scale * |A z + a0|^2 = 0.5 z'Qz + b'z + c``.

    ``acc = A z + a0`` stacks the T interior accelerations ``p_{k-1} - 2 p_k + p_{k+1}`` of the
    full path; ``A = kron(D, I_2)`` with ``D`` tridiagonal (1, -2, 1), and ``a0`` carries the
    fixed start (first acceleration) and goal (last one).
    """
    D = -2.0 * np.eye(T) + np.eye(T, k=1) + np.eye(T, k=-1)
    A = np.kron(D, np.eye(2))
    a0 = np.zeros(2 * T)
    a0[0:2] += start
    a0[2 * T - 2 :] += goal
    return 2.0 * scale * A.T @ A, 2.0 * scale * A.T @ a0, float(scale * a0 @ a0)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class TrajectoryProblem:
    """A built trajectory program plus the numpy helpers the experiments need.

    Attributes
    ----------
    prog : the MathematicalProgram (cost, clearance constraint, workspace box).
    waypoints : (T, 2) Drake Variables; ``decision_variables`` is their flattening (module
        order ``[x_1, y_1, ..., x_T, y_T]``).
    start, goal : (2,) fixed endpoints. centres (K, 2), radii (K,) : obstacles.
    margin : required clearance. workspace : (2, 2) ``[[x_lo, y_lo], [x_hi, y_hi]]``.
    cost_scale : ``s`` in the cost (1, or ``1/dt**4``).
    cost_binding, clearance_binding (None when K == 0), workspace_binding : the bindings.
    """

    prog: MathematicalProgram
    waypoints: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    centres: np.ndarray
    radii: np.ndarray
    margin: float
    workspace: np.ndarray
    cost_scale: float
    cost_binding: Binding[QuadraticCost]
    clearance_binding: Optional[Binding[Constraint]]
    workspace_binding: Binding[BoundingBoxConstraint]
    vectorized: bool

    # ---- sizes / variables -------------------------------------------------------------
    @property
    def num_waypoints(self) -> int:
        return int(self.waypoints.shape[0])

    @property
    def num_obstacles(self) -> int:
        return int(self.radii.shape[0])

    @property
    def num_vars(self) -> int:
        return 2 * self.num_waypoints

    @property
    def num_clearance_rows(self) -> int:
        return (self.num_waypoints + 1) * self.num_obstacles

    @property
    def decision_variables(self) -> np.ndarray:
        """(2T,) flattened waypoint Variables, in the order every array here uses."""
        return self.waypoints.reshape(-1)

    # ---- cost ---------------------------------------------------------------------------
    def cost_matrices(self) -> Tuple[np.ndarray, np.ndarray, float]:
        """``(Q, b, c)`` with ``f(z) = 0.5 z'Qz + b'z + c`` (Drake's QuadraticCost form)."""
        return _acceleration_cost_matrices(
            self.num_waypoints, self.start, self.goal, self.cost_scale
        )

    def acceleration_hessian(self) -> np.ndarray:
        """Constant Hessian of the cost, ``Q = 2 s (A'A)`` (2T, 2T), Drake's ``Q``.

        Symmetric positive definite and banded: ``H[i, j] != 0`` only if ``|i - j| <= 4`` and
        ``i - j`` is even (x and y decouple; it is ``kron(2 s D'D, I_2)`` with ``D`` the
        tridiagonal second difference). Meant as a preconditioner / metric for the integrator.
        """
        return self.cost_matrices()[0]

    def acceleration_cost(self, X: np.ndarray) -> np.ndarray:
        """(n,) cost computed directly from the paths (not from the matrices)."""
        P = self.path(X)
        acc = P[:, :-2] - 2.0 * P[:, 1:-1] + P[:, 2:]
        return self.cost_scale * np.sum(acc * acc, axis=(1, 2))

    # ---- constraints --------------------------------------------------------------------
    def clearance(self, z: np.ndarray) -> np.ndarray:
        """Per-point constraint function (float or AutoDiffXd), see module docstring."""
        return segment_circle_clearance(z, self.start, self.goal, self.centres, self.radii)

    def clearance_batch(self, Z: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Batch constraint function: Z (n, 2T) -> values (n, m), jacobian (n, m, 2T)."""
        return segment_circle_clearance_batch(Z, self.start, self.goal, self.centres, self.radii)

    # ---- helpers on particles -----------------------------------------------------------
    def _as_particles(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        if X.ndim == 1:
            X = X[None, :]
        if X.ndim != 2 or X.shape[1] != self.num_vars:
            raise ValueError(f"X must have shape (n, {self.num_vars}); got {X.shape}")
        return X

    def path(self, X: np.ndarray) -> np.ndarray:
        """(n, T+2, 2) full paths (start, waypoints, goal) from particles (n, 2T)."""
        X = self._as_particles(X)
        n, T = X.shape[0], self.num_waypoints
        P = np.empty((n, T + 2, 2))
        P[:, 0] = self.start
        P[:, -1] = self.goal
        P[:, 1:-1] = X.reshape(n, T, 2)
        return P

    def min_clearance(self, X: np.ndarray) -> np.ndarray:
        """(n,) smallest segment-circle signed distance minus ``margin`` (>= 0 is feasible)."""
        X = self._as_particles(X)
        if self.num_obstacles == 0:
            return np.full(X.shape[0], np.inf)
        values = segment_circle_clearance_batch(
            X, self.start, self.goal, self.centres, self.radii, gradients=False
        )
        return values.min(axis=1) - self.margin

    def swept_angles(self, X: np.ndarray) -> np.ndarray:
        """(n, K) total signed angle (rad) the path sweeps around each obstacle centre.

        Sum over segments of the principal angle between ``p_s - c`` and ``p_{s+1} - c``
        (exact for straight segments not through ``c``). Positive = counterclockwise.
        """
        P = self.path(X)
        U = P[:, :, None, :] - self.centres[None, None, :, :]  # (n, T+2, K, 2)
        a, b = U[:, :-1], U[:, 1:]
        cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
        dot = np.sum(a * b, axis=-1)
        return np.sum(np.arctan2(cross, dot), axis=1)

    def _straight_line_angles(self) -> np.ndarray:
        a = self.start[None, :] - self.centres
        b = self.goal[None, :] - self.centres
        cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        return np.arctan2(cross, np.sum(a * b, axis=1))

    def winding_numbers(self, X: np.ndarray) -> np.ndarray:
        """(n, K) ints: winding number around each centre of the loop path + (goal -> start).

        ``w = round((Theta - Theta0) / 2 pi)`` with ``Theta`` the path's swept angle and
        ``Theta0`` the straight line's; exactly integer-valued for paths missing the centres.
        0 means "same side as the straight line".
        """
        w = (self.swept_angles(X) - self._straight_line_angles()[None, :]) / (2.0 * np.pi)
        return np.rint(w).astype(int)

    def homotopy_signature(self, X: np.ndarray) -> np.ndarray:
        """(n, K) ints: on which side the path passes each obstacle.

        Defined as ``sigma = 2 w + sgn(Theta0)`` (see :meth:`winding_numbers`), i.e. the odd
        integer nearest ``Theta / pi``: ``+1`` = the path goes once counterclockwise past the
        centre (centre on the path's left), ``-1`` = clockwise (centre on the path's right),
        ``+-3, ...`` = extra loops. ``sgn(Theta0)`` is a per-problem constant, so the label is
        a homotopy invariant with no per-particle thresholding (robust even when a centre lies
        on the start-goal line). For a centre collinear with start and goal but *outside* the
        segment (``Theta0 = 0``), ``sgn = 0`` and labels are even (0 = not wrapped).
        A path through a centre (necessarily infeasible) gets a deterministic but arbitrary
        label. Equal signatures <=> equal winding vectors; that separates every class of paths that
        pass each obstacle at most once (the abelian invariant of the plane minus the centres).
        """
        th0 = self._straight_line_angles()
        s0 = np.where(np.abs(th0) < 1e-12, 0, np.sign(th0)).astype(int)
        return 2 * self.winding_numbers(X) + s0[None, :]

    def count_homotopy_classes(self, X: np.ndarray, tol: Optional[float] = None) -> int:
        """Number of distinct homotopy signatures among the particles.

        If ``tol`` is given, only particles with ``min_clearance >= -tol`` count (classes of
        infeasible particles are not real solutions).
        """
        X = self._as_particles(X)
        if tol is not None:
            X = X[self.min_clearance(X) >= -tol]
        if X.shape[0] == 0:
            return 0
        if self.num_obstacles == 0:
            return 1
        return int(np.unique(self.homotopy_signature(X), axis=0).shape[0])

    def straight_line(self) -> np.ndarray:
        """(2T,) waypoints evenly spaced on the straight start-goal line."""
        T = self.num_waypoints
        s = np.arange(1, T + 1) / (T + 1)
        return (self.start[None, :] + s[:, None] * (self.goal - self.start)[None, :]).reshape(-1)

    def initial_particles(
        self,
        n: int,
        rng: Union[np.random.Generator, int, None] = None,
        kind: str = "perturbed",
        scale: Optional[float] = None,
        num_modes: int = 3,
    ) -> np.ndarray:
        """(n, 2T) starting particles.

        ``kind="perturbed"``: the straight line plus ``sum_{m=1..M} a_m sin(m pi s)`` with
        ``a_m ~ N(0, (scale/m)^2 I_2)`` per particle (smooth, zero at the endpoints, so the
        initial set covers several homotopy classes); ``scale`` defaults to 0.2 |goal - start|.
        ``kind="straight"``: the straight line plus N(0, 1e-3^2) noise (tests whether the
        sampler can leave a single, infeasible, initialisation). Both are clipped to the
        workspace.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n must be a positive int; got {n!r}")
        if (
            isinstance(num_modes, bool)
            or not isinstance(num_modes, (int, np.integer))
            or num_modes < 1
        ):
            raise ValueError(f"num_modes must be a positive int; got {num_modes!r}")
        rng = np.random.default_rng(rng)
        T = self.num_waypoints
        base = self.straight_line()[None, :].repeat(n, axis=0)
        if kind == "straight":
            X = base + 1e-3 * rng.standard_normal(base.shape)
        elif kind == "perturbed":
            if scale is None:
                scale = 0.2 * float(np.linalg.norm(self.goal - self.start))
            if not np.isfinite(scale) or scale < 0:
                raise ValueError(f"scale must be a finite non-negative float; got {scale!r}")
            s = np.arange(1, T + 1) / (T + 1)
            modes = np.arange(1, num_modes + 1)
            basis = np.sin(np.pi * modes[:, None] * s[None, :])  # (M, T)
            amps = rng.standard_normal((n, num_modes, 2)) * (scale / modes)[None, :, None]
            offs = np.einsum("nmc,mt->ntc", amps, basis).reshape(n, 2 * T)
            X = base + offs
        else:
            raise ValueError(f"kind must be 'perturbed' or 'straight'; got {kind!r}")
        lo = np.tile(self.workspace[0], T)
        hi = np.tile(self.workspace[1], T)
        return np.clip(X, lo, hi)


# --------------------------------------------------------------------------------------------
# Builder
# --------------------------------------------------------------------------------------------


def _point(x: ArrayLike2, name: str) -> np.ndarray:
    try:
        p = np.asarray(x, dtype=float).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a 2D point; got {x!r}") from e
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be a finite 2D point; got {x!r}")
    return p


def _parse_obstacles(obstacles: ObstaclesLike) -> Tuple[np.ndarray, np.ndarray]:
    if isinstance(obstacles, tuple) and len(obstacles) == 2:
        centres = np.asarray(obstacles[0], dtype=float)
        radii = np.asarray(obstacles[1], dtype=float).reshape(-1)
        if centres.size == 0:
            centres = centres.reshape(0, 2)
    else:
        arr = np.asarray(obstacles, dtype=float)
        if arr.size == 0:
            arr = arr.reshape(0, 3)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(
                "obstacles must be a (K, 3) array of [cx, cy, r] rows or a (centres (K, 2), "
                f"radii (K,)) tuple; got shape {arr.shape}"
            )
        centres, radii = arr[:, :2], arr[:, 2]
    if centres.ndim != 2 or centres.shape[1] != 2 or radii.shape != (centres.shape[0],):
        raise ValueError(
            f"obstacles: centres must be (K, 2) and radii (K,); got {centres.shape}, {radii.shape}"
        )
    if not (np.all(np.isfinite(centres)) and np.all(np.isfinite(radii))):
        raise ValueError("obstacles must be finite")
    if np.any(radii <= 0):
        raise ValueError(f"obstacles: radii must be positive; got {radii}")
    return centres, radii


def _checked_sizes(num_waypoints, margin, dt):
    """(T, margin, cost scale) from the builder's scalar arguments, checked."""
    if isinstance(num_waypoints, bool) or not isinstance(num_waypoints, (int, np.integer)):
        raise TypeError(f"num_waypoints must be an int; got {num_waypoints!r}")
    if num_waypoints < 1:
        raise ValueError(f"num_waypoints must be >= 1; got {num_waypoints}")
    try:
        margin = float(margin)
    except (TypeError, ValueError) as e:
        raise ValueError(f"margin must be a float; got {margin!r}") from e
    if not np.isfinite(margin) or margin < 0:
        raise ValueError(f"margin must be finite and >= 0; got {margin}")
    if dt is not None:
        dt = float(dt)
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be a positive finite float or None; got {dt}")
    return int(num_waypoints), margin, (1.0 if dt is None else dt**-4)


def _check_endpoints_clear(start_p, goal_p, centres, radii, margin) -> None:
    for name, p in (("start", start_p), ("goal", goal_p)):
        clear = np.linalg.norm(centres - p[None, :], axis=1) - radii
        bad = np.nonzero(clear <= margin)[0]
        if bad.size:
            raise ValueError(
                f"{name} {p.tolist()} is within margin={margin} of obstacle(s) {bad.tolist()} "
                f"(clearance {clear[bad].tolist()}); it must clear every obstacle by more "
                "than the margin"
            )


def _workspace_box(workspace, default_obstacles_used: bool, start_p, goal_p, centres,
                   radii) -> np.ndarray:
    """The waypoints' box (see :func:`make_trajectory_problem`), checked to hold the ends."""
    K = radii.shape[0]
    if workspace is None:
        if default_obstacles_used:
            ws = np.array(DEFAULT_WORKSPACE, dtype=float)
        else:
            pad = max(1.0, 0.25 * float(np.linalg.norm(goal_p - start_p)))
            pts_lo = [start_p, goal_p] + ([np.min(centres - radii[:, None], axis=0)] if K else [])
            pts_hi = [start_p, goal_p] + ([np.max(centres + radii[:, None], axis=0)] if K else [])
            ws = np.array([np.min(pts_lo, axis=0) - pad, np.max(pts_hi, axis=0) + pad])
    else:
        try:
            ws = np.asarray(workspace, dtype=float)
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"workspace must be [[x_lo, y_lo], [x_hi, y_hi]]; got {workspace!r}"
            ) from e
        if ws.shape != (2, 2) or not np.all(np.isfinite(ws)):
            raise ValueError(f"workspace must be a finite (2, 2) array; got {workspace!r}")
        if np.any(ws[0] >= ws[1]):
            raise ValueError(f"workspace lower corner must be < upper corner; got {ws.tolist()}")
    for name, p in (("start", start_p), ("goal", goal_p)):
        if np.any(p < ws[0]) or np.any(p > ws[1]):
            raise ValueError(f"{name} {p.tolist()} lies outside workspace {ws.tolist()}")
    return ws


def _add_clearance(prog, z, T, start_p, goal_p, centres, radii, margin, vectorized: bool):
    """The segment-circle clearance binding (margin <= clearance), batched or per point."""
    m = (T + 1) * radii.shape[0]
    lb = np.full(m, margin)
    ub = np.full(m, np.inf)

    def per_point(zz: np.ndarray) -> np.ndarray:
        return segment_circle_clearance(zz, start_p, goal_p, centres, radii)

    def batch(Z: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        return segment_circle_clearance_batch(Z, start_p, goal_p, centres, radii)

    description = "segment_circle_clearance"
    if not vectorized:
        return prog.AddConstraint(per_point, lb, ub, z, description)
    try:
        from drake_svgd.evaluators import AddVectorizedConstraint
    except ImportError as e:
        raise ImportError(
            "vectorized=True needs drake_svgd.evaluators.AddVectorizedConstraint, "
            "which is not available; pass vectorized=False to use prog.AddConstraint"
        ) from e
    return AddVectorizedConstraint(prog, batch, lb, ub, z, func=per_point,
                                   description=description)


def make_trajectory_problem(
    num_waypoints: int = 20,
    obstacles: Optional[ObstaclesLike] = None,
    start: ArrayLike2 = DEFAULT_START,
    goal: ArrayLike2 = DEFAULT_GOAL,
    margin: float = DEFAULT_MARGIN,
    workspace: Optional[ArrayLike2] = None,
    vectorized: bool = True,
    dt: Optional[float] = None,
) -> TrajectoryProblem:
    """Build the 2D trajectory program of paper Section V-A.

    Parameters
    ----------
    num_waypoints : T >= 1 free waypoints (2T decision variables).
    obstacles : (K, 3) ``[cx, cy, r]`` rows or ``(centres, radii)``; ``None`` uses
        :func:`default_obstacles` (which assumes the default start/goal). K = 0 is allowed.
    start, goal : fixed endpoints; each must clear every obstacle by more than ``margin``.
    margin : required signed distance (>= 0) between every segment and every circle.
    workspace : ``[[x_lo, y_lo], [x_hi, y_hi]]`` box for the waypoints; ``None`` uses
        ``DEFAULT_WORKSPACE`` with default obstacles, else the bounding box of start, goal and
        the discs padded by ``max(1, 0.25 |goal - start|)``.
    vectorized : register the clearance with
        ``drake_svgd.evaluators.AddVectorizedConstraint`` (batch evaluation for the Stein core;
        default). ``False`` uses plain ``prog.AddConstraint`` with the per-point function.
    dt : if given, the cost is scaled by ``1/dt**4`` (true finite-difference acceleration);
        ``None`` leaves it unscaled (sum of squared second differences).

    Returns
    -------
    TrajectoryProblem
    """
    T, margin, cost_scale = _checked_sizes(num_waypoints, margin, dt)
    start_p = _point(start, "start")
    goal_p = _point(goal, "goal")
    if obstacles is None:
        centres, radii = default_obstacles()
    else:
        centres, radii = _parse_obstacles(obstacles)
    K = radii.shape[0]
    _check_endpoints_clear(start_p, goal_p, centres, radii, margin)
    ws = _workspace_box(workspace, obstacles is None, start_p, goal_p, centres, radii)

    prog = MathematicalProgram()
    # A flat vector (not NewContinuousVariables(T, 2), which Drake stores column-major), so
    # prog.decision_variables() is exactly z = [x_1, y_1, x_2, y_2, ...] and particles can be
    # passed straight to prog.EvalBinding / Solve / SetInitialGuessForAllVariables.
    z = prog.NewContinuousVariables(2 * T, "w")
    W = z.reshape(T, 2)

    Q, b, c = _acceleration_cost_matrices(T, start_p, goal_p, cost_scale)
    cost_binding = prog.AddQuadraticCost(Q, b, c, z, is_convex=True)
    cost_binding.evaluator().set_description("acceleration")

    box = prog.AddBoundingBoxConstraint(np.tile(ws[0], T), np.tile(ws[1], T), z)
    box.evaluator().set_description("workspace")
    clearance_binding = (_add_clearance(prog, z, T, start_p, goal_p, centres, radii, margin,
                                        vectorized) if K > 0 else None)

    return TrajectoryProblem(
        prog=prog,
        waypoints=W,
        start=_readonly(start_p),
        goal=_readonly(goal_p),
        centres=_readonly(centres),
        radii=_readonly(radii),
        margin=margin,
        workspace=_readonly(ws),
        cost_scale=float(cost_scale),
        cost_binding=cost_binding,
        clearance_binding=clearance_binding,
        workspace_binding=box,
        vectorized=bool(vectorized) and K > 0,
    )
