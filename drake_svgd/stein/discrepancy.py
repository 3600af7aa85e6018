r"""How far a particle set is from the target: the kernelized Stein discrepancy (KSD).

The KSD needs only the particles and the target's score s(x) = grad log p(x) = -alpha grad
f(x) at them, no normalising constant and no reference samples, so it is cheap enough to
compute on every result (O(n^2 d), tiled). For a target p and a kernel k,

.. math::

    \mathrm{KSD}^2 = \frac{1}{n^2} \sum_{i,j} k_0(x_i, x_j), \qquad
    k_0(x, y) = \langle \xi(x, \cdot), \xi(y, \cdot) \rangle_{\mathcal H^d},
    \quad \xi(x, \cdot) = s(x) k(x, \cdot) + \nabla_x k(x, \cdot),

which is zero in expectation over pairs of independent exact draws (Stein's identity) and
grows when the particles are spread unlike p. The kernel is the inverse multiquadric
k(x, y) = (1 + |x - y|^2 / l^2)^(-1/2) of Gorham & Mackey (2017), whose KSD controls weak
convergence (a KSD going to 0 means the particles converge to p; a Gaussian kernel's KSD
can go to 0 on sets that do not), with l = the median pairwise distance of the particles.

Constraints. Stein's identity needs test functions that respect the feasible set:

* **equalities** h(x) = 0 (a manifold M): the test functions are tangent, P(x) g(x) with P
  the orthogonal projector onto the null space of the equality Jacobian at x. The score
  enters through its tangent part P s (the density exp(-alpha f) is taken relative to the
  surface measure of M), the kernel's gradients and the differences x - y through their
  projections, and a curved M adds its mean-curvature vector kappa (the divergence of
  the moving projector, kappa_c = sum_ab P_ab d_b P_ac; -x / r^2 on a circle of radius r).
  :func:`mean_curvature` computes kappa by central differences of the Jacobian. Without
  kappa (``curvature=None``) the measure is exact on affine equality sets and biased on
  curved ones: exact draws then score above the i.i.d. reference by an amount set by the
  curvature against the score.
* **inequalities and box faces** g(x) <= 0 (one-sided): the default,
  ``inequality_mode="weight"``, multiplies the test functions by a weight w(x) that vanishes
  on every face, w = prod_k (1 - exp(-max(-g_k, 0) / delta_k)) with delta_k = l times the
  median |grad g_k| (w ≈ 1 - exp(-distance / l)). Stein's identity then holds for the
  truncated target, and an atom on a face is seen through grad w (its particles score
  |grad w|^2 > 0 and nothing cancels it). A particle outside (g > 0) is treated like one on
  the face (w = 0, the inward one-sided gradient). ``inequality_mode="project"`` instead treats
  a row with g > -``active_tolerance`` like an equality (its gradient is removed from the
  tangent space); that is the right operator for a set that lives on the face, but a
  one-sided face is not such a set: particles stacked on it become invisible
  (their whole test space is projected away in a 1-D example), so use it only to ask
  "is the spread along the face right".

Readable numbers. For independent exact draws the off-diagonal terms average to zero, so
the expected KSD^2 of an i.i.d. sample of size n is (1/n^2) sum_i k_0(x_i, x_i), computed
here from the particles' own scores: ``reference``. ``ratio = ksd / reference`` is about 1
for an i.i.d.-quality set, below 1 for a set better spread than i.i.d. (SVGD at its fixed
point aims there), and grows like sqrt(n) times the set's distance from p when the set is
wrong. How far above 1 chance alone takes it depends on the target, so the verdict is a
test: ``p_value`` is the wild-bootstrap p-value of the KSD (Rademacher multipliers e,
e^T K_0 e / n^2 against KSD^2; Chwialkowski, Strathmann & Gretton 2016; Liu, Lee & Jordan
2016): the probability that an i.i.d. exact sample of this size looks at least this far
off. ``trusted`` is ``p_value >= SIGNIFICANCE`` (1 %): "these particles are
indistinguishable from exact draws by this test". A set of particles that is better than
i.i.d. has ratio < 1 and a large p-value. The bootstrap costs O(n^2 B) on top of the KSD's
O(n^2 d); its multipliers come from the ``rng`` passed in (a fixed seed by default, so a
result is reproducible).

Limits. The KSD sees what the score sees: it cannot detect a missing mode separated by a
region of negligible density (the score is locally right on each mode); it is a statement
about the particles as a sample, not about any one particle; the bootstrap assumes
independent particles, and SVGD's particles are not independent, so for them the p-value
is a yardstick (how far off an i.i.d. set of this size would have to be), not an exact
false-alarm rate; and it assumes the score passed is
the target's (a cost gradient of another program measures the distance to that program).
At a face it resolves stacks at the face weight's length (l times ``face_scale``): a stack
on a face where the exact law has much of its mass within that length can pass at small n,
so ``fraction_on_faces`` reports stacks directly (the target has none).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import numpy as np

from .kernels import median_heuristic_from_particles

__all__ = [
    "SteinDiscrepancy",
    "stein_discrepancy",
    "problem_stein_discrepancy",
    "tangent_normals",
    "face_weights",
    "mean_curvature",
    "SIGNIFICANCE",
    "IMQ_BETA",
    "MoveTrust",
    "move_trust",
    "MIXING_LIMIT",
    "DRIFT_LIMIT",
    "STUCK_LIMIT",
]

#: Exponent of the inverse multiquadric kernel (Gorham & Mackey's beta in (-1, 0)).
IMQ_BETA = -0.5
#: Level of the bootstrap test: ``trusted`` when ``p_value >= SIGNIFICANCE``.
SIGNIFICANCE = 0.01
#: Bootstrap draws: p-values resolve to 1 / (B + 1), well below ``SIGNIFICANCE``.
NUM_BOOTSTRAP = 200
# Row block of the tiled pass: blocks of about this many pair entries (x d for the
# constrained path) keep the temporaries near 30 MB.
_BLOCK_ENTRIES = 4_000_000


class SteinDiscrepancy(NamedTuple):
    """The KSD of a particle set and how to read it (module docstring).

    Attributes
    ----------
    ksd : float
        sqrt of the V-statistic (1/n^2) sum_ij k_0(x_i, x_j).
    reference : float
        sqrt((1/n^2) sum_i k_0(x_i, x_i)): the expected KSD of n independent exact draws.
    ratio : float
        ``ksd / reference``: ~1 i.i.d.-like, < 1 better, >> 1 wrong.
    p_value : float
        Wild-bootstrap p-value of the KSD under "the particles are exact i.i.d. draws".
    trusted : bool
        ``p_value >= SIGNIFICANCE``.
    bandwidth : float
        The kernel length l.
    fraction_on_faces : float
        Fraction of particles with an inequality row or box side above
        -``active_tolerance`` (on a face or outside). The target has no mass there, so any
        stack is a defect; the KSD says whether it is one this n can distinguish.
    """

    ksd: float
    reference: float
    ratio: float
    p_value: float
    trusted: bool
    bandwidth: float
    fraction_on_faces: float


def _median_distance(X: np.ndarray) -> float:
    # median_heuristic_from_particles returns median |x_i - x_j|^2 / log(n + 1) times its
    # factor: with factor log(n + 1) it is the median squared distance itself (and 1.0
    # when all particles coincide), through its sub-sampled median above 1e5 pairs.
    n = X.shape[0]
    return float(np.sqrt(median_heuristic_from_particles(X, factor=np.log(n + 1.0))))


def tangent_normals(jacobian: np.ndarray, rank_tolerance: float = 1e-10) -> np.ndarray:
    """An orthonormal basis N (n, d, m) of the row space of each particle's Jacobian (n, m, d).

    Columns beyond the rank are zero, so P = I - N N^T is the projector onto the null
    space (the tangent space of the constraint set) whatever the rank.
    """
    n, m, d = jacobian.shape
    if m == 0:
        return np.zeros((n, d, 0))
    _, sv, Vt = np.linalg.svd(jacobian, full_matrices=False)      # Vt (n, k, d)
    keep = sv > rank_tolerance * np.maximum(sv[:, :1], np.finfo(float).tiny)
    return np.swapaxes(Vt * keep[:, :, None], 1, 2)


def _project(N: np.ndarray, V: np.ndarray) -> np.ndarray:
    """P V for per-particle vectors V (n, d)."""
    if N.shape[2] == 0:
        return V
    return V - np.einsum("ndm,nm->nd", N, np.einsum("ndm,nd->nm", N, V))


def face_weights(values: np.ndarray, jacobian: np.ndarray, length: float):
    """The face weight w (n,) and its inward gradient (n, d) for rows g(x) <= 0.

    w = prod_k (1 - exp(-rho_k)), rho_k = max(-g_k, 0) / delta_k, delta_k = length times
    the median over particles of |grad g_k| (a constant per row, so w is a fixed function
    of x and grad w is exact). On or outside a face the inward one-sided gradient is used.
    """
    n, m = values.shape
    if m == 0:
        return np.ones(n), np.zeros((n, jacobian.shape[2]))
    norms = np.linalg.norm(jacobian, axis=2)
    delta = length * np.maximum(np.median(norms, axis=0), np.finfo(float).tiny)
    rho = np.maximum(-values, 0.0) / delta
    factor = -np.expm1(-rho)                                     # 1 - exp(-rho), (n, m)
    w = np.prod(factor, axis=1)
    # d factor_k / dx = exp(-rho_k) d rho_k / dx, d rho_k / dx = -grad g_k / delta_k (inward).
    dfactor = (np.exp(-rho) / delta)[:, :, None] * (-jacobian)
    others = np.empty_like(factor)
    for k in range(m):                                           # m is a row count, small
        others[:, k] = np.prod(np.delete(factor, k, axis=1), axis=1)
    grad = np.einsum("nm,nmd->nd", others, dfactor)
    return w, grad


def mean_curvature(equality_jacobian: Callable[[np.ndarray], np.ndarray], X: np.ndarray,
                   step: float = 1e-5, rank_tolerance: float = 1e-10) -> np.ndarray:
    """Mean-curvature vector kappa (n, d) of the equality set at each particle.

    kappa_c = sum_{a,b} P_ab d_b P_ac with P(x) the tangent projector built from
    ``equality_jacobian(X) -> (n, m, d)``; d_b P by central differences of step
    ``step * max(1, |x|)`` along each axis (2 d Jacobian evaluations of the whole set).
    Only tangent derivatives enter (P weights them), so the Jacobian's extension off the
    set does not matter. Zero on an affine set; -x / r^2 on a circle of radius r.
    """
    X = np.asarray(X, float)
    n, d = X.shape
    N = tangent_normals(np.asarray(equality_jacobian(X), float), rank_tolerance)
    P = np.eye(d)[None] - np.einsum("nam,nbm->nab", N, N)
    kappa = np.zeros((n, d))
    eps = step * np.maximum(1.0, np.abs(X).max(axis=1))
    for b in range(d):
        E = np.zeros_like(X)
        E[:, b] = eps
        Np = tangent_normals(np.asarray(equality_jacobian(X + E), float), rank_tolerance)
        Nm = tangent_normals(np.asarray(equality_jacobian(X - E), float), rank_tolerance)
        dP = -(np.einsum("nam,nbm->nab", Np, Np) - np.einsum("nam,nbm->nab", Nm, Nm))
        dP /= (2.0 * eps)[:, None, None]
        kappa += np.einsum("na,nac->nc", P[:, :, b], dP)
    return kappa


def _stein_kernel_sum(X, A, w, N, length, beta, block=None, multipliers=None):
    """sum_ij k_0(x_i, x_j) for the feature xi(x) = A(x) k(x, .) + w(x) P(x) grad_x k(x, .),
    and e_b^T K_0 e_b for each column of ``multipliers`` (n, B) (None: no bootstrap).

    k_0 = (a_i . a_j) u^b + (2 b u^(b-1) / l^2) [w_i a_j . P_i r - w_j a_i . P_j r]
          - (2 b / l^2) w_i w_j [u^(b-1) tr(P_i P_j) + 2 (b-1) u^(b-2) (P_i r).(P_j r) / l^2]
    with r = x_i - x_j and u = 1 + |r|^2 / l^2 (the gradient and the Hessian of the IMQ
    kernel, contracted with the projectors).
    """
    n, d = X.shape
    m = N.shape[2]
    l2 = length * length
    Xc = X - X.mean(axis=0)
    sq = np.einsum("ij,ij->i", Xc, Xc)
    total = 0.0
    boot = None if multipliers is None else np.zeros(multipliers.shape[1])
    if block is None:
        block = max(1, _BLOCK_ENTRIES // (n * (d if m else 1)))
    for i0 in range(0, n, block):
        i1 = min(n, i0 + block)
        Xi, Ai, wi = Xc[i0:i1], A[i0:i1], w[i0:i1]
        r2 = np.maximum(sq[i0:i1, None] + sq[None, :] - 2.0 * Xi @ Xc.T, 0.0)
        u = 1.0 + r2 / l2
        ub = u ** beta
        ub1 = ub / u
        aa = Ai @ A.T
        if m == 0:
            # P = I: a_j . r = a_j . x_i - a_j . x_j, and so on, through matrix products.
            aj_r = Xi @ A.T - np.einsum("jd,jd->j", A, Xc)[None, :]
            ai_r = np.einsum("id,id->i", Ai, Xi)[:, None] - Ai @ Xc.T
            trace = float(d)
            PrPr = r2
        else:
            R = Xi[:, None, :] - Xc[None, :, :]                      # (b, n, d)
            Ni = N[i0:i1]
            NiR = np.einsum("idm,ijd->ijm", Ni, R)
            NjR = np.einsum("jdm,ijd->ijm", N, R)
            PiR = R - np.einsum("idm,ijm->ijd", Ni, NiR)
            PjR = R - np.einsum("jdm,ijm->ijd", N, NjR)
            aj_r = np.einsum("jd,ijd->ij", A, PiR)
            ai_r = np.einsum("id,ijd->ij", Ai, PjR)
            NiNj = np.einsum("idm,jdk->ijmk", Ni, N)
            fro_i = np.einsum("idm,idm->i", Ni, Ni)
            fro_j = np.einsum("jdm,jdm->j", N, N)
            trace = d - fro_i[:, None] - fro_j[None, :] + np.einsum("ijmk,ijmk->ij", NiNj, NiNj)
            PrPr = np.einsum("ijd,ijd->ij", PiR, PjR)
        cross = (2.0 * beta / l2) * ub1 * (wi[:, None] * aj_r - w[None, :] * ai_r)
        second = -(2.0 * beta / l2) * (wi[:, None] * w[None, :]) * (
            ub1 * trace + 2.0 * (beta - 1.0) * (ub1 / u) * PrPr / l2)
        K0 = aa * ub + cross + second
        total += float(np.sum(K0))
        if multipliers is not None:
            boot += np.einsum("ib,ib->b", multipliers[i0:i1], K0 @ multipliers)
    return total, boot


def stein_discrepancy(X: np.ndarray, scores: np.ndarray, *,
                      equality_jacobian: Optional[np.ndarray] = None,
                      curvature: Optional[np.ndarray] = None,
                      inequalities: Optional[np.ndarray] = None,
                      inequality_jacobian: Optional[np.ndarray] = None,
                      lower: Optional[np.ndarray] = None, upper: Optional[np.ndarray] = None,
                      inequality_mode: str = "weight", active_tolerance: float = 1e-6,
                      bandwidth: Optional[float] = None, face_scale: float = 1.0,
                      num_bootstrap: int = NUM_BOOTSTRAP,
                      rng: Optional[np.random.Generator] = None,
                      block_size: Optional[int] = None) -> SteinDiscrepancy:
    """IMQ kernelized Stein discrepancy of particles ``X`` (n, d) against a target score.

    Parameters
    ----------
    X : (n, d) array
        The particles.
    scores : (n, d) array
        grad log p at the particles: -alpha grad f(x) for p ∝ exp(-alpha f).
    equality_jacobian : (n, m_h, d) array or None
        Jacobian of h(x) = 0 at each particle; the test functions are tangent to it.
    curvature : (n, d) array or None
        Mean-curvature vector of the equality set (:func:`mean_curvature`); None omits it
        (exact for affine equalities).
    inequalities, inequality_jacobian : (n, m_g), (n, m_g, d) arrays or None
        Rows g(x) <= 0 and their Jacobians.
    lower, upper : (d,) arrays or None
        The box; each finite side is one more row g <= 0.
    inequality_mode : {"weight", "project"}
        How the one-sided rows enter (module docstring).
    active_tolerance : float
        A row with g > -active_tolerance is active: counted in ``fraction_on_faces`` and,
        with ``"project"``, removed from the tangent space.
    bandwidth : float or None
        The IMQ length l; None takes the median pairwise distance.
    face_scale : float
        The face weight's length, relative to l (``inequality_mode="weight"``): smaller
        resolves thinner stacks at a face, at the price of a noisier statistic.
    num_bootstrap : int
        Wild-bootstrap draws B for ``p_value`` (0: no test; ``p_value`` is NaN and
        ``trusted`` False).
    rng : numpy.random.Generator or None
        Source of the bootstrap multipliers; None uses ``default_rng(0)``.
    block_size : int or None
        Rows per tile; None keeps a tile near 30 MB.
    """
    X = np.asarray(X, float)
    S = np.asarray(scores, float)
    n, d = X.shape
    if S.shape != X.shape:
        raise ValueError(f"`scores` must have the particles' shape {X.shape}, got {S.shape}")
    if inequality_mode not in ("weight", "project"):
        raise ValueError(f"`inequality_mode` must be 'weight' or 'project', got "
                         f"{inequality_mode!r}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(S))):
        raise ValueError("`X` and `scores` must be finite")
    length = float(bandwidth) if bandwidth is not None else _median_distance(X)

    g_rows = [np.asarray(inequalities, float).reshape(n, -1)] if inequalities is not None \
        else [np.zeros((n, 0))]
    g_jac = [np.asarray(inequality_jacobian, float).reshape(n, -1, d)] \
        if inequalities is not None else [np.zeros((n, 0, d))]
    for bound, sign in ((lower, -1.0), (upper, 1.0)):
        if bound is None:
            continue
        bound = np.broadcast_to(np.asarray(bound, float), (d,))
        idx = np.flatnonzero(np.isfinite(bound))
        g_rows.append(sign * (X[:, idx] - bound[idx]))
        J = np.zeros((n, idx.size, d))
        J[:, np.arange(idx.size), idx] = sign
        g_jac.append(J)
    G, JG = np.concatenate(g_rows, axis=1), np.concatenate(g_jac, axis=1)

    normal_rows = [np.asarray(equality_jacobian, float).reshape(n, -1, d)] \
        if equality_jacobian is not None else []
    if inequality_mode == "project" and G.shape[1]:
        normal_rows.append(JG * (G > -active_tolerance)[:, :, None])
        w, grad_w = np.ones(n), np.zeros((n, d))
    else:
        w, grad_w = face_weights(G, JG, face_scale * length)
    N = tangent_normals(np.concatenate(normal_rows, axis=1)) if normal_rows \
        else np.zeros((n, d, 0))

    drift = S if curvature is None else S + np.asarray(curvature, float)
    # The feature's value part: w (P s + kappa) + P grad w (the kernel-free part of
    # T_M(w g) = [w (P s + kappa) + P grad w] . g + w tr(P grad g)).
    A = w[:, None] * (_project(N, S) + (drift - S)) + _project(N, grad_w)
    rng = np.random.default_rng(0) if rng is None else rng
    E = rng.choice([-1.0, 1.0], size=(n, num_bootstrap)) if num_bootstrap > 0 else None
    total, boot = _stein_kernel_sum(X, A, w, N, length, IMQ_BETA, block_size, E)
    # k_0(x, x) = |a|^2 + (-2 beta / l^2) w^2 tr(P): u = 1 and the cross terms vanish at r = 0.
    tr_P = d - np.einsum("ndm,ndm->n", N, N)
    diagonal = float(np.sum(np.einsum("nd,nd->n", A, A) - 2.0 * IMQ_BETA * w * w * tr_P
                            / length ** 2))
    ksd = float(np.sqrt(max(total, 0.0))) / n
    reference = float(np.sqrt(max(diagonal, 0.0))) / n
    ratio = ksd / reference if reference > 0 else float("inf")
    p_value = (float((1 + np.sum(boot >= total)) / (num_bootstrap + 1)) if E is not None
               else float("nan"))
    on_faces = float(np.mean(np.any(G > -active_tolerance, axis=1))) if G.shape[1] else 0.0
    return SteinDiscrepancy(ksd=ksd, reference=reference, ratio=ratio, p_value=p_value,
                            trusted=bool(p_value >= SIGNIFICANCE), bandwidth=length,
                            fraction_on_faces=on_faces)


def problem_stein_discrepancy(problem, X: np.ndarray, alpha: float, *,
                              curvature: bool = True, **kwargs) -> SteinDiscrepancy:
    """:func:`stein_discrepancy` of particles on a :class:`~.problem.BatchedProblem`.

    Scores -alpha grad f, the equality Jacobians (and, with ``curvature``, the
    mean-curvature vector by :func:`mean_curvature`: 2 d more evaluations), the inequality
    rows and the box all come from ``problem.evaluate``.
    """
    X = np.asarray(X, float)
    ev = problem.evaluate(X, gradients=True)
    eq_jac = ev.equality_jacobian if problem.num_equalities else None
    kappa = None
    if eq_jac is not None and curvature:
        kappa = mean_curvature(lambda Y: problem.evaluate(Y, gradients=True).equality_jacobian,
                               X)
    return stein_discrepancy(X, -alpha * ev.cost_gradient, equality_jacobian=eq_jac,
                             curvature=kappa, inequalities=ev.inequalities,
                             inequality_jacobian=ev.inequality_jacobian,
                             lower=problem.lower, upper=problem.upper, **kwargs)


# --------------------------------------------------------- trust from exact moves (cheap)
#: The verdict's thresholds (:func:`move_trust`): the moves forgot at least 30 % of where
#: they started in every coordinate (jump ratio 1 - correlation >= 0.3; its estimate from
#: 100 particles has a standard deviation of about 0.1, and the smallest of d coordinates
#: is taken), the set's per-coordinate mean and log variance moved by less than
#: ``DRIFT_LIMIT`` i.i.d. standard errors between the start and the end of those moves, and
#: at most ``STUCK_LIMIT`` of the particles never moved.
MIXING_LIMIT = 0.3
DRIFT_LIMIT = 4.0
STUCK_LIMIT = 0.1


class MoveTrust(NamedTuple):
    """A cheap verdict from Metropolis-adjusted moves that leave the target invariant: a set
    drawn from the target keeps its law under them, so if the moves carried the set
    somewhere else, the set was not (yet) the target's.

    ``acceptance`` the moves' acceptance rate; ``jump_ratio`` (d,) per coordinate, the mean
    over particles of the squared jump from the first to the last set, over twice the last
    set's variance (1 - the start-end correlation for a stationary set: 0 for chains that
    did not move, about 1 for chains whose ends are independent of their starts);
    ``effective_size`` n times the smallest jump ratio r as r / (2 - r), the i.i.d. size of
    a set of AR(1)-correlated pairs (a proxy: how many of the particles are independent of
    where the moves began); ``never_moved`` the fraction of particles no move was accepted
    for (infeasible starts included); ``mean_drift``, ``spread_drift`` the largest change
    over coordinates of the mean and of the log variance (and of the log total variance)
    between the first and the last set, in i.i.d. standard errors (sqrt(2 var / n);
    sqrt(2 (kurtosis - 1) / n), over n d_eff draws for the total); ``trusted`` the
    verdict of :func:`move_trust`; ``reasons`` what failed, in words; ``num_moves`` the
    moves compared; ``modes`` the check of the modes' weights (a ``modes.ModeCheck``) when
    the moves jumped between modes, else None.
    """

    acceptance: float
    jump_ratio: np.ndarray
    effective_size: float
    never_moved: float
    mean_drift: float
    spread_drift: float
    trusted: bool
    reasons: tuple
    num_moves: int
    modes: Optional[object] = None

    def __str__(self) -> str:
        verdict = "trusted" if self.trusted else "NOT trusted (" + "; ".join(self.reasons) + ")"
        text = (f"{verdict}: acceptance {self.acceptance:.2f}, jump ratio "
                f"{float(np.min(self.jump_ratio, initial=np.inf)):.2f} (smallest coordinate), "
                f"effective size {self.effective_size:.0f}, never moved "
                f"{self.never_moved:.0%}, drift of mean {self.mean_drift:.1f} / spread "
                f"{self.spread_drift:.1f} standard errors over {self.num_moves} moves")
        if self.modes is not None:
            shares = ", ".join(f"{s:.2f}/{m:.2f}" for s, m in zip(self.modes.shares,
                                                                 self.modes.masses))
            text += (f"; {self.modes.num_modes} modes, share/mass {shares}, jump acceptance "
                     f"{self.modes.acceptance:.2f}")
        return text


def move_trust(first: np.ndarray, last: np.ndarray, num_accepted: np.ndarray,
               acceptance: float, num_moves: int, modes=None) -> MoveTrust:
    """The :class:`MoveTrust` of ``num_moves`` exact moves that took ``first`` (n, d) to
    ``last`` (n, d) with ``num_accepted`` (n,) accepted moves per particle.

    The rule: ``trusted`` when the smallest jump ratio is at least :data:`MIXING_LIMIT` (the
    moves went far enough for the drift to mean something), both drifts are below
    :data:`DRIFT_LIMIT` (the set kept its law), and at most :data:`STUCK_LIMIT` of the
    particles never moved. The standard errors are those of independent sets; the two sets
    compared are positively correlated, which shrinks the drift of a stationary set, so the
    limit errs toward trusting less often falsely. With ``modes`` (a ``modes.ModeCheck``)
    the modes' weights must pass too.
    """
    first = np.asarray(first, float)
    last = np.asarray(last, float)
    n, d = last.shape
    never_moved = float(np.mean(np.asarray(num_accepted) == 0)) if n else 1.0
    if n < 2 or num_moves == 0:
        return MoveTrust(float(acceptance), np.zeros(d), 0.0, never_moved, float("inf"),
                         float("inf"), False, ("no moves to judge from",), int(num_moves),
                         modes)
    var_last = last.var(axis=0)
    var_first = first.var(axis=0)
    spread = var_last > 0        # a coordinate constant in the last set has nothing to mix
    jump = np.ones(d)
    jump[spread] = np.mean((last - first)[:, spread] ** 2, axis=0) / (2.0 * var_last[spread])
    smallest = float(np.min(jump, initial=1.0))
    r = min(max(smallest, 0.0), 1.0)
    effective = n * r / (2.0 - r)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_drift = np.abs(last.mean(axis=0) - first.mean(axis=0)) / np.sqrt(
            (var_first + var_last) / n)
        # The standard error of a log sample variance is sqrt((kurtosis - 1) / n) (Gaussian:
        # sqrt(2 / n)); the kurtosis from the last set, at least a Gaussian's.
        centred = last - last.mean(axis=0)
        kurtosis = np.where(spread, np.mean(centred ** 4, axis=0) / var_last ** 2, 3.0)
        kurtosis = np.maximum(kurtosis, 3.0)
        spread_drift = np.abs(np.log(var_last / var_first)) / np.sqrt(2 * (kurtosis - 1) / n)
        # The total variance pools the coordinates: its log has the standard error of
        # n * d_eff draws, d_eff = (sum lambda)^2 / sum lambda^2 over the last set's
        # covariance eigenvalues (d for an isotropic set, 1 for a set on a line).
        eigenvalues = np.clip(np.linalg.eigvalsh(np.atleast_2d(np.cov(last.T, bias=True))),
                              0.0, None)
        d_eff = (np.sum(eigenvalues) ** 2 / np.sum(eigenvalues ** 2)
                 if np.sum(eigenvalues) > 0 else 1.0)
        total_drift = np.abs(np.log(np.sum(var_last) / np.sum(var_first))) / np.sqrt(
            2 * (np.mean(kurtosis) - 1) / (n * d_eff))
        spread_drift = np.append(spread_drift, total_drift)
    mean_drift = float(np.max(np.nan_to_num(mean_drift, nan=0.0, posinf=np.inf), initial=0.0))
    # 0 / 0 (constant in both sets) is no drift; a spread grown from none is infinite.
    spread_drift = float(np.max(np.nan_to_num(spread_drift, nan=0.0, posinf=np.inf),
                                initial=0.0))
    reasons = []
    if smallest < MIXING_LIMIT:
        reasons.append(f"the moves did not mix (jump ratio {smallest:.2f} < {MIXING_LIMIT})")
    if mean_drift >= DRIFT_LIMIT:
        reasons.append(f"the mean drifted {mean_drift:.1f} standard errors under exact moves")
    if spread_drift >= DRIFT_LIMIT:
        reasons.append(f"the spread drifted {spread_drift:.1f} standard errors under exact "
                       "moves")
    if never_moved > STUCK_LIMIT:
        reasons.append(f"{never_moved:.0%} of the particles never moved")
    if modes is not None and not modes.trusted:
        reasons.extend(modes.reasons)
    return MoveTrust(float(acceptance), jump, float(effective), never_moved, mean_drift,
                     spread_drift, not reasons, tuple(reasons), int(num_moves), modes)
