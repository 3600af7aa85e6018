r"""Targets p(x) ∝ exp(-alpha f(x)) on a feasible set, each with an exact sampler and moments.

Each :class:`ExactTarget` carries a builder of the pydrake ``MathematicalProgram`` exactly as a
user writes it, an exact numpy sampler (seeded by the caller's ``Generator``), the cost f as a
formula (to check the program against), and the exact per-coordinate mean and variance.
Densities on an equality set are relative to its surface measure (arc length on the circle).

* ``gaussian`` (d = 2 ... 100): f = |x|^2 / 2, no constraints, alpha = 1: N(0, I).
* ``half_line_exponential``: f = x, box x >= 0, alpha = 1: Exp(1) (mean 1, variance 1).
* ``polytope_gaussian``: f = |x - c|^2 / 2, c = (1/2, 1/2), on the triangle x1 >= -1/2,
  x2 >= -1/2, x1 + x2 <= 1 (three linear rows); the unconstrained mode c lies on the face
  x1 + x2 = 1. Exact draws by rejection from N(c, I); moments by one-dimensional quadrature
  of the closed-form inner integral over x2.
* ``plane_gaussian``: f = |x|^2 / 2 on the plane A x = b, A = (1, 1, 1), b = 1. With x0 =
  A^T (A A^T)^-1 b (the plane's point nearest 0, orthogonal to its directions) and V an
  orthonormal basis of null(A), x = x0 + V z gives |x|^2 = |x0|^2 + |z|^2, so z ~ N(0, I)
  and x ~ N(x0, V V^T) = N(A^T (A A^T)^-1 b, I - A^T (A A^T)^-1 A): mean 1/3, variance 2/3.
* ``von_mises_circle``: f = -kappa x1 on the circle x1^2 + x2^2 = 1, alpha = 1, kappa = 2:
  the angle is von Mises(0, kappa); E x1 = I1/I0, var x1 = (1 + I2/I0)/2 - (I1/I0)^2,
  E x2 = 0, var x2 = (1 - I2/I0)/2 (I_k the modified Bessel functions at kappa).
* ``half_circle_von_mises``: the same cost and circle with the half-plane x2 >= 0 (a linear
  inequality row): the truncated von Mises on theta in [0, pi], whose mode theta = 0 is on the
  face. The density is symmetric about 0, so |theta| of a von Mises draw is exact; E x1 =
  I1/I0, E x2 = E|sin theta| = 2 sinh(kappa) / (pi kappa I0), E x2^2 = (1 - I2/I0)/2.

Targets with several modes (``modes`` labels a point's mode, ``mode_masses`` is the exact
share of each) and a stiff one:

* ``double_well`` (d = 2 or 5, alpha = 1 or 3): f = 4 (x1^2 - 1)^2 + 0.3 x1 + |x_{2:}|^2 / 2
  on the box [-3, 3]^d, a written ``Expression`` cost. The density factorises: x1 has two
  wells, the tilt puts less mass in x1 > 0 (0.364 at alpha = 1, 0.146 at alpha = 3, by
  quadrature); the others are N(0, 1/alpha) truncated at +-3. Exact draws: x1 by rejection
  from the uniform on [-3, 3] under the density's maximum, the others by rejection from
  the untruncated normal.
* ``three_modes``: f = -log(10 N1 + 3 N2 + N3), N_k = exp(-|x - c_k|^2 / (2 0.5^2)) with
  centres (-3, 0), (3, 0), (0, 3.5) on the box [-6, 6]^2, alpha = 1: a mixture whose modes
  hold 10 : 3 : 1 of the mass (the box cuts less than 1e-8 of any).
* ``hyperbola_arcs``: f = 0.3 x1 + x2^2 / 4 on x1^2 - x2^2 = 1 inside the box [-3, 3]^2,
  alpha = 1: an equality set of two arcs (x1 >= 1 and x1 <= -1) that no path on the set
  joins. On arc s = +-1, x = (s cosh t, sinh t) with |t| <= arccosh 3 and arc length
  sqrt(cosh 2t) dt; masses and moments by quadrature in t, exact draws by choosing the arc
  by its mass and t by rejection under the arc's maximum density.
* ``acrobot_reach``: ``InverseKinematics`` of Drake's acrobot (links 1 m and 2 m, from the
  pydrake wheel) on the box [-pi, pi]^2: ``AddPositionCost`` pulling the arm's tip to
  (1.5, -1.5) in the arm's plane (weight 4) and ``AddQuadraticErrorCost`` on the elbow toward
  +1 rad (0.1 (q2 - 1)^2), alpha = 1. Two elbow branches (q2 > 0 and q2 < 0) reach the point,
  the cost prefers one. With the tip at (-sin q1 - 2 sin(q1 + q2), -cos q1 - 2 cos(q1 + q2)),
  masses and moments by quadrature on a fine grid of the box; exact draws by rejection from
  the uniform on the box (exp(-alpha f) <= 1: both costs are squares).
* ``acrobot_distance``: the same arm with the tip exactly 2.5 m from the shoulder
  (``AddPointToPointDistanceConstraint``), which holds on two lines q2 = +-arccos(5/16) that
  no path joins, the tip pulled toward (1.5, -1.5) (weight 1) and the elbow toward +1 rad
  (the same 0.1 (q2 - 1)^2): masses and moments by quadrature in q1 on each line, exact
  draws by choosing the line by its mass and q1 by rejection.
* ``linear_gaussian`` (d = 20 or 100, condition 1e2 or 1e4): f = x^T A x / 2, A = Q diag(l)
  Q^T with l log-spaced from 1 to the condition number and Q a fixed random rotation, on
  five fixed random linear equalities B x = c. With x = x_p + Z z (Z an orthonormal basis of
  null(B)), z ~ N(-S Z^T A x_p, S), S = (Z^T A Z)^-1: the exact mean and covariance.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Optional, Sequence, Tuple

import numpy as np

__all__ = [
    "ExactTarget",
    "EXACT_TARGET_NAMES",
    "MULTIMODAL_TARGETS",
    "STIFF_TARGETS",
    "make_exact_target",
    "exact_targets",
    "moment_scores",
    "mode_scores",
    "direction_scores",
]

EXACT_TARGET_NAMES = ("gaussian", "half_line_exponential", "polytope_gaussian",
                      "plane_gaussian", "von_mises_circle", "half_circle_von_mises",
                      "double_well", "three_modes", "hyperbola_arcs", "acrobot_reach",
                      "acrobot_distance", "linear_gaussian")
#: The targets with several modes, and the stiff one, with the parameters the benchmark and
#: the tests use.
MULTIMODAL_TARGETS = (("double_well", {"num_vars": 2, "alpha": 1.0}),
                      ("double_well", {"num_vars": 2, "alpha": 3.0}),
                      ("double_well", {"num_vars": 5, "alpha": 1.0}),
                      ("double_well", {"num_vars": 5, "alpha": 3.0}),
                      ("three_modes", {}),
                      ("hyperbola_arcs", {}),
                      ("acrobot_reach", {}),
                      ("acrobot_distance", {}))
STIFF_TARGETS = (("linear_gaussian", {"num_vars": 20, "condition": 1e2}),
                 ("linear_gaussian", {"num_vars": 20, "condition": 1e4}),
                 ("linear_gaussian", {"num_vars": 100, "condition": 1e2}),
                 ("linear_gaussian", {"num_vars": 100, "condition": 1e4}))

VON_MISES_KAPPA = 2.0
POLYTOPE_CENTER = np.array([0.5, 0.5])
POLYTOPE_FLOOR = -0.5     # x1 >= -1/2 and x2 >= -1/2
POLYTOPE_SUM = 1.0        # x1 + x2 <= 1
PLANE_A = np.array([[1.0, 1.0, 1.0]])
PLANE_B = np.array([1.0])


@dataclass(frozen=True)
class ExactTarget:
    """One target: program builder, exact sampler, cost formula and exact moments.

    Attributes
    ----------
    name : str
    num_vars : int
    alpha : float
        Inverse temperature of p ∝ exp(-alpha f) (the ``SvgdOptions.alpha`` to solve with).
    build : callable
        ``build() -> (prog, x)``: a fresh pydrake ``MathematicalProgram`` and its variables.
    sample : callable
        ``sample(n, rng) -> (n, d)`` exact independent draws.
    cost : callable
        ``cost(X) -> (n,)``: f as a formula, for checking the program.
    mean, variance : (d,) arrays
        Exact per-coordinate moments.
    modes : callable, optional
        ``modes(X) -> (n,)`` the mode of each point (0..K-1), for targets with several.
    mode_masses : (K,) array, optional
        The exact share of the mass in each mode.
    covariance : (d, d) array, optional
        The exact covariance, where its eigen-directions are the question (a stiff target).
    parameters : str
        The builder's parameters in words (for labels).
    """

    name: str
    num_vars: int
    alpha: float
    build: Callable[[], Tuple[object, np.ndarray]]
    sample: Callable[[int, np.random.Generator], np.ndarray]
    cost: Callable[[np.ndarray], np.ndarray]
    mean: np.ndarray
    variance: np.ndarray
    modes: Optional[Callable[[np.ndarray], np.ndarray]] = None
    mode_masses: Optional[np.ndarray] = None
    covariance: Optional[np.ndarray] = None
    parameters: str = ""

    @property
    def label(self) -> str:
        if self.name == "gaussian":
            return f"{self.name} (d={self.num_vars})"
        return f"{self.name} ({self.parameters})" if self.parameters else self.name


def _new_program(d: int):
    from pydrake.solvers import MathematicalProgram
    prog = MathematicalProgram()
    return prog, prog.NewContinuousVariables(d, "x")


def _gaussian(num_vars: int = 2) -> ExactTarget:
    if not (isinstance(num_vars, int) and num_vars >= 1):
        raise ValueError(f"`num_vars` of the gaussian target must be a positive int, got "
                         f"{num_vars!r}")

    def build():
        prog, x = _new_program(num_vars)
        prog.AddQuadraticCost(np.eye(num_vars), np.zeros(num_vars), x)   # |x|^2 / 2
        return prog, x

    return ExactTarget(
        name="gaussian", num_vars=num_vars, alpha=1.0, build=build,
        sample=lambda n, rng: rng.standard_normal((n, num_vars)),
        cost=lambda X: 0.5 * np.sum(np.asarray(X) ** 2, axis=1),
        mean=np.zeros(num_vars), variance=np.ones(num_vars))


def _half_line_exponential() -> ExactTarget:
    def build():
        prog, x = _new_program(1)
        prog.AddLinearCost(np.ones(1), 0.0, x)
        prog.AddBoundingBoxConstraint(0.0, np.inf, x)
        return prog, x

    return ExactTarget(
        name="half_line_exponential", num_vars=1, alpha=1.0, build=build,
        sample=lambda n, rng: rng.exponential(1.0, size=(n, 1)),
        cost=lambda X: np.asarray(X)[:, 0].copy(),
        mean=np.ones(1), variance=np.ones(1))


def _inside_polytope(X: np.ndarray) -> np.ndarray:
    return ((X[:, 0] >= POLYTOPE_FLOOR) & (X[:, 1] >= POLYTOPE_FLOOR)
            & (X[:, 0] + X[:, 1] <= POLYTOPE_SUM))


def _polytope_moments() -> Tuple[np.ndarray, np.ndarray]:
    """Mean and variance on the triangle by quadrature over x1 of closed forms in x2.

    For y = x2 - c2 on [lo, hi] = [floor - c2, sum - x1 - c2]: int phi = Phi(hi) - Phi(lo),
    int y phi = phi(lo) - phi(hi), int y^2 phi = [Phi(y) - y phi(y)]_lo^hi.
    """
    from scipy.integrate import quad
    from scipy.stats import norm
    c1, c2 = POLYTOPE_CENTER
    a, s = POLYTOPE_FLOOR, POLYTOPE_SUM

    def inner(x1):
        lo, hi = a - c2, s - x1 - c2
        m0 = norm.cdf(hi) - norm.cdf(lo)
        m1 = norm.pdf(lo) - norm.pdf(hi)
        m2 = (norm.cdf(hi) - hi * norm.pdf(hi)) - (norm.cdf(lo) - lo * norm.pdf(lo))
        # Moments of x2 = y + c2 over the slice, times the x1 density.
        w = norm.pdf(x1 - c1)
        return w * m0, w * (m1 + c2 * m0), w * (m2 + 2 * c2 * m1 + c2 * c2 * m0)

    span = (a, s - a)
    opts = dict(epsabs=1e-13, epsrel=1e-12, limit=200)
    Z = quad(lambda t: inner(t)[0], *span, **opts)[0]
    ex1 = quad(lambda t: t * inner(t)[0], *span, **opts)[0] / Z
    ex1sq = quad(lambda t: t * t * inner(t)[0], *span, **opts)[0] / Z
    ex2 = quad(lambda t: inner(t)[1], *span, **opts)[0] / Z
    ex2sq = quad(lambda t: inner(t)[2], *span, **opts)[0] / Z
    return np.array([ex1, ex2]), np.array([ex1sq - ex1 ** 2, ex2sq - ex2 ** 2])


def _polytope_gaussian() -> ExactTarget:
    c = POLYTOPE_CENTER

    def build():
        prog, x = _new_program(2)
        prog.AddQuadraticCost(np.eye(2), -c, 0.5 * float(c @ c), x)   # |x - c|^2 / 2
        A = np.array([[-1.0, 0.0], [0.0, -1.0], [1.0, 1.0]])
        ub = np.array([-POLYTOPE_FLOOR, -POLYTOPE_FLOOR, POLYTOPE_SUM])
        prog.AddLinearConstraint(A, np.full(3, -np.inf), ub, x)
        return prog, x

    def sample(n, rng):
        out, have = [], 0
        while have < n:
            X = c + rng.standard_normal((2 * n + 16, 2))   # acceptance is about 0.5
            X = X[_inside_polytope(X)]
            out.append(X)
            have += len(X)
        return np.concatenate(out)[:n]

    mean, variance = _polytope_moments()
    return ExactTarget(
        name="polytope_gaussian", num_vars=2, alpha=1.0, build=build, sample=sample,
        cost=lambda X: 0.5 * np.sum((np.asarray(X) - c) ** 2, axis=1),
        mean=mean, variance=variance)


def _plane_gaussian() -> ExactTarget:
    A, b = PLANE_A, PLANE_B
    d = A.shape[1]
    pinv = A.T @ np.linalg.inv(A @ A.T)
    x0 = pinv @ b
    P = np.eye(d) - pinv @ A                       # projector onto null(A): V V^T

    def build():
        prog, x = _new_program(d)
        prog.AddQuadraticCost(np.eye(d), np.zeros(d), x)
        prog.AddLinearEqualityConstraint(A, b, x)
        return prog, x

    return ExactTarget(
        name="plane_gaussian", num_vars=d, alpha=1.0, build=build,
        # P is symmetric and idempotent, so z P with z ~ N(0, I) has covariance P P^T = P.
        sample=lambda n, rng: x0 + rng.standard_normal((n, d)) @ P,
        cost=lambda X: 0.5 * np.sum(np.asarray(X) ** 2, axis=1),
        mean=x0.copy(), variance=np.diag(P).copy())


def _circle_program(kappa: float, half_plane: bool):
    prog, x = _new_program(2)
    prog.AddLinearCost(np.array([-kappa, 0.0]), 0.0, x)          # f = -kappa x1
    prog.AddConstraint(x[0] ** 2 + x[1] ** 2 == 1.0)
    if half_plane:
        prog.AddLinearConstraint(np.array([[0.0, 1.0]]), np.zeros(1), np.full(1, np.inf), x)
    return prog, x


def _von_mises(kappa: float, half_plane: bool) -> ExactTarget:
    from scipy.special import iv
    r1, r2 = iv(1, kappa) / iv(0, kappa), iv(2, kappa) / iv(0, kappa)
    ex1, ex1sq, ex2sq = r1, 0.5 * (1 + r2), 0.5 * (1 - r2)
    ex2 = 2 * np.sinh(kappa) / (np.pi * kappa * iv(0, kappa)) if half_plane else 0.0

    def sample(n, rng):
        theta = rng.vonmises(0.0, kappa, size=n)
        if half_plane:
            theta = np.abs(theta)
        return np.c_[np.cos(theta), np.sin(theta)]

    return ExactTarget(
        name="half_circle_von_mises" if half_plane else "von_mises_circle", num_vars=2,
        alpha=1.0, build=lambda: _circle_program(kappa, half_plane), sample=sample,
        cost=lambda X: -kappa * np.asarray(X)[:, 0],
        mean=np.array([ex1, ex2]), variance=np.array([ex1sq - ex1 ** 2, ex2sq - ex2 ** 2]))


def _rejection(density: Callable[[np.ndarray], np.ndarray], lo: float, hi: float,
               ceiling: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """n exact draws on [lo, hi] of the (unnormalised) 1-D ``density`` <= ``ceiling``."""
    out, have = [], 0
    while have < n:
        t = rng.uniform(lo, hi, size=4 * n + 64)
        keep = t[rng.uniform(0.0, ceiling, size=t.size) < density(t)]
        out.append(keep)
        have += keep.size
    return np.concatenate(out)[:n]


def _ceiling(density: Callable[[np.ndarray], np.ndarray], lo: float, hi: float) -> float:
    """A bound on a smooth 1-D density on [lo, hi]: its maximum on a fine grid, refined
    around the best grid point, with a 5 % margin."""
    from scipy.optimize import minimize_scalar
    grid = np.linspace(lo, hi, 20001)
    values = density(grid)
    i = int(np.argmax(values))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    top = minimize_scalar(lambda t: -float(density(np.array([t]))[0]), bounds=(a, b),
                          method="bounded").fun
    return 1.05 * max(float(values[i]), -float(top))


def _double_well(num_vars: int = 2, alpha: float = 1.0) -> ExactTarget:
    from scipy.integrate import quad
    if not (isinstance(num_vars, int) and num_vars >= 1):
        raise ValueError(f"`num_vars` of the double well must be a positive int, got "
                         f"{num_vars!r}")
    if not (np.isfinite(alpha) and alpha > 0):
        raise ValueError(f"`alpha` of the double well must be positive, got {alpha!r}")
    half = 3.0

    def well(t):
        return 4.0 * (t * t - 1.0) ** 2 + 0.3 * t

    def density(t):
        return np.exp(-alpha * (well(t) - well(-1.0)))

    opts = dict(epsabs=0.0, epsrel=1e-12, limit=200, points=[-1.0, 1.0])
    Z = quad(density, -half, half, **opts)[0]
    mass_plus = quad(density, 0.0, half, epsabs=0.0, epsrel=1e-12, limit=200)[0] / Z
    m1 = quad(lambda t: t * density(t), -half, half, **opts)[0] / Z
    v1 = quad(lambda t: t * t * density(t), -half, half, **opts)[0] / Z - m1 ** 2
    from scipy.stats import norm
    sd = 1.0 / np.sqrt(alpha)
    a = half / sd
    # Variance of N(0, sd^2) truncated to [-a sd, a sd].
    v_gauss = sd ** 2 * (1.0 - 2.0 * a * norm.pdf(a) / (2.0 * norm.cdf(a) - 1.0))
    ceiling = _ceiling(density, -half, half)

    def build():
        prog, x = _new_program(num_vars)
        expression = 4.0 * (x[0] * x[0] - 1.0) ** 2 + 0.3 * x[0]
        for i in range(1, num_vars):
            expression = expression + 0.5 * x[i] * x[i]
        prog.AddCost(expression)
        prog.AddBoundingBoxConstraint(-half, half, x)
        return prog, x

    def sample(n, rng):
        X = np.empty((n, num_vars))
        X[:, 0] = _rejection(density, -half, half, ceiling, n, rng)
        for i in range(1, num_vars):
            out, have = [], 0
            while have < n:
                z = sd * rng.standard_normal(n + 16)
                out.append(z[np.abs(z) <= half])
                have += out[-1].size
            X[:, i] = np.concatenate(out)[:n]
        return X

    def cost(X):
        X = np.asarray(X, float)
        return well(X[:, 0]) + 0.5 * np.sum(X[:, 1:] ** 2, axis=1)

    return ExactTarget(
        name="double_well", num_vars=num_vars, alpha=float(alpha), build=build,
        sample=sample, cost=cost,
        mean=np.r_[m1, np.zeros(num_vars - 1)], variance=np.r_[v1, np.full(num_vars - 1,
                                                                           v_gauss)],
        modes=lambda X: (np.asarray(X)[:, 0] > 0.0).astype(int),
        mode_masses=np.array([1.0 - mass_plus, mass_plus]),
        parameters=f"d={num_vars}, alpha={alpha:g}")


THREE_MODE_CENTRES = np.array([[-3.0, 0.0], [3.0, 0.0], [0.0, 3.5]])
THREE_MODE_WEIGHTS = np.array([10.0, 3.0, 1.0])
THREE_MODE_SD = 0.5


def _three_modes() -> ExactTarget:
    c, w, sd, half = THREE_MODE_CENTRES, THREE_MODE_WEIGHTS, THREE_MODE_SD, 6.0
    masses = w / w.sum()

    def build():
        from pydrake.symbolic import exp, log
        prog, x = _new_program(2)
        mixture = sum(float(wk) * exp(-((x[0] - ck[0]) ** 2 + (x[1] - ck[1]) ** 2)
                                      / (2.0 * sd ** 2)) for wk, ck in zip(w, c))
        prog.AddCost(-log(mixture))
        prog.AddBoundingBoxConstraint(-half, half, x)
        return prog, x

    def sample(n, rng):
        out, have = [], 0
        while have < n:
            k = rng.choice(3, size=n + 16, p=masses)
            X = c[k] + sd * rng.standard_normal((k.size, 2))
            out.append(X[np.all(np.abs(X) <= half, axis=1)])
            have += out[-1].shape[0]
        return np.concatenate(out)[:n]

    def cost(X):
        X = np.asarray(X, float)
        d2 = np.sum((X[:, None, :] - c[None]) ** 2, axis=2)
        return -np.log(np.sum(w[None] * np.exp(-d2 / (2.0 * sd ** 2)), axis=1))

    mean = masses @ c
    second = masses @ (c ** 2 + sd ** 2)
    return ExactTarget(
        name="three_modes", num_vars=2, alpha=1.0, build=build, sample=sample, cost=cost,
        mean=mean, variance=second - mean ** 2,
        modes=lambda X: np.argmin(np.sum((np.asarray(X)[:, None, :] - c[None]) ** 2,
                                         axis=2), axis=1),
        mode_masses=masses)


def _hyperbola_arcs() -> ExactTarget:
    from scipy.integrate import quad
    half = 3.0
    t_max = float(np.arccosh(half))

    def arc_density(sign):
        def density(t):
            x1, x2 = sign * np.cosh(t), np.sinh(t)
            return np.exp(-(0.3 * x1 + 0.25 * x2 * x2)) * np.sqrt(np.cosh(2.0 * t))
        return density

    opts = dict(epsabs=0.0, epsrel=1e-10, limit=500)
    masses, moments = [], []
    for sign in (1.0, -1.0):
        g = arc_density(sign)
        Z = quad(g, -t_max, t_max, **opts)[0]
        masses.append(Z)
        powers = (lambda t, s=sign: s * np.cosh(t), np.sinh, lambda t: np.cosh(t) ** 2,
                  lambda t: np.sinh(t) ** 2)
        moments.append([quad(lambda t, f=f, g=g: f(t) * g(t), -t_max, t_max, **opts)[0]
                        for f in powers])
    masses = np.array(masses)
    total = masses.sum()
    m = np.sum(np.array(moments), axis=0) / total
    ceilings = [_ceiling(arc_density(sign), -t_max, t_max) for sign in (1.0, -1.0)]

    def build():
        prog, x = _new_program(2)
        prog.AddLinearCost(np.array([0.3, 0.0]), 0.0, x)
        prog.AddQuadraticCost(np.diag([0.0, 0.5]), np.zeros(2), x)
        prog.AddConstraint(x[0] * x[0] - x[1] * x[1] == 1.0)
        prog.AddBoundingBoxConstraint(-half, half, x)
        return prog, x

    def sample(n, rng):
        arc = rng.choice(2, size=n, p=masses / total)
        X = np.empty((n, 2))
        for k, sign in enumerate((1.0, -1.0)):
            rows = np.flatnonzero(arc == k)
            t = _rejection(arc_density(sign), -t_max, t_max, ceilings[k], rows.size, rng)
            X[rows, 0], X[rows, 1] = sign * np.cosh(t), np.sinh(t)
        return X

    return ExactTarget(
        name="hyperbola_arcs", num_vars=2, alpha=1.0, build=build, sample=sample,
        cost=lambda X: 0.3 * np.asarray(X)[:, 0] + 0.25 * np.asarray(X)[:, 1] ** 2,
        mean=m[:2], variance=m[2:] - m[:2] ** 2,
        # Arc 0 is x1 >= 1 (the cost's tilt makes it the lighter one).
        modes=lambda X: (np.asarray(X)[:, 0] < 0.0).astype(int),
        mode_masses=masses / total)


ACROBOT_TIP_TARGET = np.array([1.5, -1.5])     # (x, z) in the arm's plane [m]
ACROBOT_ELBOW_NOMINAL = 1.0                    # rad
ACROBOT_ELBOW_WEIGHT = 0.1                     # f has 0.1 (q2 - 1)^2
ACROBOT_DISTANCE = 2.5                         # m


def _acrobot_tip(Q: np.ndarray) -> np.ndarray:
    """(n, 2) the acrobot's tip (x, z) at joint angles Q (n, 2) (links 1 m and 2 m, hanging
    down at 0, rotations about +y)."""
    q1, q12 = Q[:, 0], Q[:, 0] + Q[:, 1]
    return np.c_[-np.sin(q1) - 2.0 * np.sin(q12), -np.cos(q1) - 2.0 * np.cos(q12)]


def _acrobot_ik(position_weight: float, distance: Optional[float]):
    """The acrobot's ``InverseKinematics`` (see the module docstring); (prog, q, keepalive)."""
    from pydrake.multibody.inverse_kinematics import InverseKinematics
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    from .drake_programs import ACROBOT_SDF
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModelsFromUrl(ACROBOT_SDF)
    plant.Finalize()
    context = plant.CreateDefaultContext()
    ik = InverseKinematics(plant, context, with_joint_limits=False)
    q = ik.q()
    prog = ik.get_mutable_prog()
    lower_link = plant.GetFrameByName("lower_link")
    tip = np.array([0.0, 0.0, -2.0])
    # The arm moves in the plane y = 0.25 (the lower link's offset): the target and the
    # shoulder point are taken in it.
    target = np.array([ACROBOT_TIP_TARGET[0], 0.25, ACROBOT_TIP_TARGET[1]])
    ik.AddPositionCost(plant.world_frame(), target, lower_link, tip,
                       position_weight * np.eye(3))
    if distance is not None:
        ik.AddPointToPointDistanceConstraint(plant.world_frame(), np.array([0.0, 0.25, 0.0]),
                                             lower_link, tip, distance, distance)
    prog.AddQuadraticErrorCost(np.diag([0.0, ACROBOT_ELBOW_WEIGHT]),
                               np.array([0.0, ACROBOT_ELBOW_NOMINAL]), q)
    prog.AddBoundingBoxConstraint(-np.pi, np.pi, q)
    return prog, q, (ik, plant, context)


def _acrobot_cost(Q: np.ndarray, position_weight: float) -> np.ndarray:
    Q = np.asarray(Q, float)
    miss = _acrobot_tip(Q) - ACROBOT_TIP_TARGET
    return (position_weight * np.sum(miss * miss, axis=1)
            + ACROBOT_ELBOW_WEIGHT * (Q[:, 1] - ACROBOT_ELBOW_NOMINAL) ** 2)


def _acrobot_reach() -> ExactTarget:
    weight = 4.0
    grid = np.linspace(-np.pi, np.pi, 1201)
    G1, G2 = np.meshgrid(grid, grid, indexing="ij")
    Q = np.c_[G1.ravel(), G2.ravel()]
    w = np.exp(-_acrobot_cost(Q, weight))
    # Trapezoid weights on the grid.
    t = np.ones(grid.size)
    t[[0, -1]] = 0.5
    w = w * np.outer(t, t).ravel()
    total = w.sum()
    mean = (w @ Q) / total
    variance = (w @ Q ** 2) / total - mean ** 2
    upper_branch = (w @ (Q[:, 1] > 0.0)) / total

    def build():
        prog, q, keepalive = _acrobot_ik(weight, None)
        build.keepalive = keepalive
        return prog, q

    def sample(n, rng):
        out, have = [], 0
        while have < n:
            Z = rng.uniform(-np.pi, np.pi, size=(20 * n + 64, 2))
            keep = Z[rng.uniform(size=Z.shape[0]) < np.exp(-_acrobot_cost(Z, weight))]
            out.append(keep)
            have += keep.shape[0]
        return np.concatenate(out)[:n]

    return ExactTarget(
        name="acrobot_reach", num_vars=2, alpha=1.0, build=build, sample=sample,
        cost=lambda X: _acrobot_cost(X, weight), mean=mean, variance=variance,
        modes=lambda X: (np.asarray(X)[:, 1] < 0.0).astype(int),
        mode_masses=np.array([upper_branch, 1.0 - upper_branch]))


def _acrobot_distance() -> ExactTarget:
    from scipy.integrate import quad
    weight, r = 1.0, ACROBOT_DISTANCE
    elbow = float(np.arccos((r * r - 5.0) / 4.0))

    def line_density(sign):
        def density(q1):
            q1 = np.atleast_1d(np.asarray(q1, float))
            return np.exp(-_acrobot_cost(np.c_[q1, np.full(q1.size, sign * elbow)], weight))
        return density

    opts = dict(epsabs=0.0, epsrel=1e-11, limit=500)
    masses, first, second = [], [], []
    for sign in (1.0, -1.0):
        g = line_density(sign)
        Z = quad(lambda t, g=g: g(t)[0], -np.pi, np.pi, **opts)[0]
        m1 = quad(lambda t, g=g: t * g(t)[0], -np.pi, np.pi, **opts)[0]
        m2 = quad(lambda t, g=g: t * t * g(t)[0], -np.pi, np.pi, **opts)[0]
        masses.append(Z)
        first.append([m1, sign * elbow * Z])
        second.append([m2, elbow * elbow * Z])
    masses = np.array(masses)
    total = masses.sum()
    mean = np.sum(first, axis=0) / total
    variance = np.sum(second, axis=0) / total - mean ** 2
    ceilings = [_ceiling(line_density(sign), -np.pi, np.pi) for sign in (1.0, -1.0)]

    def build():
        prog, q, keepalive = _acrobot_ik(weight, r)
        build.keepalive = keepalive
        return prog, q

    def sample(n, rng):
        line = (rng.uniform(size=n) >= masses[0] / total).astype(int)
        X = np.empty((n, 2))
        for k, sign in enumerate((1.0, -1.0)):
            rows = np.flatnonzero(line == k)
            X[rows, 0] = _rejection(line_density(sign), -np.pi, np.pi, ceilings[k],
                                    rows.size, rng)
            X[rows, 1] = sign * elbow
        return X

    return ExactTarget(
        name="acrobot_distance", num_vars=2, alpha=1.0, build=build, sample=sample,
        cost=lambda X: _acrobot_cost(X, weight), mean=mean, variance=variance,
        modes=lambda X: (np.asarray(X)[:, 1] < 0.0).astype(int),
        mode_masses=masses / total)


def _linear_gaussian(num_vars: int = 20, condition: float = 1e2,
                     num_equalities: int = 5, seed: int = 0) -> ExactTarget:
    if not (isinstance(num_vars, int) and num_vars > num_equalities):
        raise ValueError(f"`num_vars` of the linear Gaussian must be an int above "
                         f"{num_equalities}, got {num_vars!r}")
    if not (np.isfinite(condition) and condition >= 1.0):
        raise ValueError(f"`condition` must be at least 1, got {condition!r}")
    d, m = num_vars, num_equalities
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((d, d)))
    A = Q @ np.diag(np.logspace(0.0, np.log10(condition), d)) @ Q.T
    A = 0.5 * (A + A.T)
    B = rng.standard_normal((m, d))
    c = rng.standard_normal(m)
    x_p = np.linalg.lstsq(B, c, rcond=None)[0]
    Z = np.linalg.svd(B)[2][m:].T
    S = np.linalg.inv(Z.T @ A @ Z)
    S = 0.5 * (S + S.T)
    mean = x_p + Z @ (-S @ Z.T @ A @ x_p)
    covariance = Z @ S @ Z.T
    root = Z @ np.linalg.cholesky(S)

    def build():
        prog, x = _new_program(d)
        prog.AddQuadraticCost(A, np.zeros(d), x)
        prog.AddLinearEqualityConstraint(B, c, x)
        return prog, x

    return ExactTarget(
        name="linear_gaussian", num_vars=d, alpha=1.0, build=build,
        sample=lambda n, rng_: mean + rng_.standard_normal((n, d - m)) @ root.T,
        cost=lambda X: 0.5 * np.einsum("ni,ij,nj->n", np.asarray(X), A, np.asarray(X)),
        mean=mean, variance=np.diag(covariance).copy(), covariance=covariance,
        parameters=f"d={d}, condition={condition:.0e}")


_BUILDERS: Dict[str, Callable[..., ExactTarget]] = {
    "gaussian": _gaussian,
    "half_line_exponential": _half_line_exponential,
    "polytope_gaussian": _polytope_gaussian,
    "plane_gaussian": _plane_gaussian,
    "von_mises_circle": lambda kappa=VON_MISES_KAPPA: _von_mises(kappa, half_plane=False),
    "half_circle_von_mises": lambda kappa=VON_MISES_KAPPA: _von_mises(kappa, half_plane=True),
    "double_well": _double_well,
    "three_modes": _three_modes,
    "hyperbola_arcs": _hyperbola_arcs,
    "acrobot_reach": _acrobot_reach,
    "acrobot_distance": _acrobot_distance,
    "linear_gaussian": _linear_gaussian,
}


def make_exact_target(name: str, **parameters) -> ExactTarget:
    """The target ``name`` (one of :data:`EXACT_TARGET_NAMES`); ``gaussian`` takes
    ``num_vars``, the von Mises targets ``kappa``."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown exact target {name!r}; known: {EXACT_TARGET_NAMES}")
    return _BUILDERS[name](**parameters)


def exact_targets(gaussian_dims: Sequence[int] = (2, 10, 100), multimodal: bool = False,
                  stiff: bool = False) -> list:
    """The unimodal targets, the Gaussian once per dimension in ``gaussian_dims``; with
    ``multimodal`` and ``stiff`` also :data:`MULTIMODAL_TARGETS` and :data:`STIFF_TARGETS`."""
    out = [make_exact_target("gaussian", num_vars=int(d)) for d in gaussian_dims]
    out += [make_exact_target(name) for name in EXACT_TARGET_NAMES[1:6]]
    if multimodal:
        out += [make_exact_target(name, **kw) for name, kw in MULTIMODAL_TARGETS]
    if stiff:
        out += [make_exact_target(name, **kw) for name, kw in STIFF_TARGETS]
    return out


def moment_scores(target: ExactTarget, X: np.ndarray) -> Dict[str, float]:
    """How a particle set's moments compare with the target's.

    ``variance_ratio``: mean over coordinates of var(X_j) / exact var_j (1 is right, < 1
    collapsed); ``mean_error``: RMS over coordinates of (mean(X_j) - exact mean_j) / exact
    std_j, in standard deviations (an i.i.d. set of n has about 1 / sqrt(n)).
    """
    X = np.asarray(X, float)
    ratio = float(np.mean(X.var(axis=0) / target.variance))
    err = (X.mean(axis=0) - target.mean) / np.sqrt(target.variance)
    return {"variance_ratio": ratio, "mean_error": float(np.sqrt(np.mean(err ** 2)))}


def mode_scores(target: ExactTarget, X: np.ndarray) -> Dict[str, np.ndarray]:
    """The particles' share of each mode against the exact masses: ``shares``, ``masses``
    and ``errors`` (K,) the difference in binomial standard errors of n independent draws
    (sqrt(m (1 - m) / n)); empty for a target without modes."""
    if target.modes is None:
        return {"shares": np.zeros(0), "masses": np.zeros(0), "errors": np.zeros(0)}
    labels = np.asarray(target.modes(np.asarray(X, float)))
    K = target.mode_masses.size
    n = labels.size
    shares = np.bincount(labels, minlength=K)[:K] / max(n, 1)
    se = np.sqrt(target.mode_masses * (1.0 - target.mode_masses) / max(n, 1))
    return {"shares": shares, "masses": target.mode_masses.copy(),
            "errors": np.abs(shares - target.mode_masses) / se}


def direction_scores(target: ExactTarget, X: np.ndarray) -> Dict[str, np.ndarray]:
    """Along each eigen-direction u of the exact covariance (nonzero eigenvalues l): the
    particles' variance u^T C u / l (``variance_ratios``) and the mean's error u^T (x - mu)
    / sqrt(l) in exact standard deviations (``mean_errors``)."""
    if target.covariance is None:
        return {"variance_ratios": np.zeros(0), "mean_errors": np.zeros(0)}
    eigenvalues, U = np.linalg.eigh(target.covariance)
    keep = eigenvalues > 1e-12 * eigenvalues.max()
    U, eigenvalues = U[:, keep], eigenvalues[keep]
    Y = (np.asarray(X, float) - target.mean) @ U
    return {"variance_ratios": Y.var(axis=0) / eigenvalues,
            "mean_errors": Y.mean(axis=0) / np.sqrt(eigenvalues)}
