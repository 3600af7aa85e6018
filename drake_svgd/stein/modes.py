r"""Modes of a particle set, Metropolis jumps between them, and the check of their weights.

SVGD's kernel flow and local Metropolis moves keep the share of particles in each mode (an
IK branch, a homotopy class of paths) where the start put it: mass does not cross a region
of low density. Here the modes are found from the particles (:func:`mode_labels`), each is
fitted with a Gaussian in a chart of the feasible set at one of its particles
(:func:`fit_modes`), and the mixture Q of those Gaussians is an independence proposal for
every particle. The Metropolis-Hastings test

.. math:: \min\left(1, \frac{p(y)\, Q(x)}{p(x)\, Q(y)}\right)

leaves p invariant whatever the mixture, so with the mixture held fixed the share of each
mode converges to the mode's mass as the jumps go on (:func:`jump`), and the proposals'
importance weights p(y) / Q(y) estimate those masses independently of where the particles
are (:func:`mode_check`): a set whose shares disagree with that estimate is not a sample of
p, whatever its moments look like.

Charts. Without equalities a component is a Gaussian on the free coordinates (a variable
with lower = upper is a constant). On {h = 0} component c lives in the tangent space at its
centre c (an orthonormal basis U of the null space of J(c), k = d - m directions): a draw
``v ~ N(mu, S)`` goes to ``y = c + U v + J(c)^T a`` with ``h(y) = 0``, ``a`` found by Newton
from 0 (the projection of Zappa, Holmes-Cerfon & Goodman 2018). Its density on the set,
relative to the surface measure, is ``N(v; mu, S) / sqrt(det(D^T D))`` with
``D = U - J(c)^T (J(y) J(c)^T)^-1 J(y) U`` the chart's derivative, and a point counts only
where Newton from ``c + U v`` returns to it (the projection picks one root of several).
Inequalities and the box are by rejection: a proposal outside has p = 0.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional, Tuple

import numpy as np

__all__ = [
    "ModeJumps",
    "ModeMixture",
    "JumpInfo",
    "ModeCheck",
    "mode_labels",
    "fit_modes",
    "sample_modes",
    "log_mode_density",
    "jump",
    "mode_check",
    "unchecked_modes",
    "MODE_LIMIT",
]

#: Largest disagreement, in combined standard errors, between a mode's share of the
#: particles and its mass estimated from the jumps' importance weights.
MODE_LIMIT = 4.0
# Components whose log density at a point is this far below the best one's add less than
# e^-30 to the mixture there: their chart is not checked at that point.
_NEGLIGIBLE = 30.0


# ---------------------------------------------------------------------------- the modes
def mode_labels(X: np.ndarray, free: Optional[np.ndarray] = None,
                max_modes: Optional[int] = None, seed: int = 0) -> np.ndarray:
    """(n,) the mode of each particle: the components of a Gaussian mixture (diagonal
    covariances) fitted by EM to the particles' leading principal coordinates, the number
    of components chosen by BIC.

    Standardised free coordinates, reduced to at most ``min(10, n // 10)`` principal
    directions (a mode split shows in the directions of largest spread; a fit in more
    directions than the particles can inform picks one component); up to ``max_modes``
    components (default ``min(8, n // 15)``), each fitted from three k-means++ starts. A
    mode split in two by the fit costs nothing but jumps inside it; two modes fitted as one
    would keep their weights, so the rule leans toward more components. Labels are 0..K-1,
    the largest mode first; deterministic for a given set (``seed``).
    """
    X = np.asarray(X, float)
    n = X.shape[0]
    if free is not None:
        X = X[:, np.asarray(free) > 0]
    K_max = max_modes if max_modes is not None else min(8, n // 15)
    if K_max < 2 or X.shape[1] == 0:
        return np.zeros(n, dtype=int)
    scale = X.std(axis=0)
    keep = scale > 1e-9 * (1.0 + np.abs(X).max(axis=0))
    if not keep.any():
        return np.zeros(n, dtype=int)
    Xs = (X[:, keep] - X[:, keep].mean(axis=0)) / scale[keep]
    q = int(min(Xs.shape[1], 10, max(n // 10, 1)))
    if q < Xs.shape[1]:
        _, _, Vt = np.linalg.svd(Xs, full_matrices=False)
        Xs = Xs @ Vt[:q].T
    rng = np.random.default_rng(seed)
    best_bic, best, best_K = np.inf, np.zeros(n, dtype=int), 1
    for K in range(1, K_max + 1):
        if K > best_K + 2:
            break                         # two more components gave no better fit
        for _ in range(1 if K == 1 else 3):
            loglik, resp = _diagonal_mixture_em(Xs, K, rng)
            if not np.isfinite(loglik):
                continue
            bic = -2.0 * loglik + (K - 1 + 2 * K * q) * np.log(n)
            if bic < best_bic:
                best_bic, best, best_K = bic, np.argmax(resp, axis=1), K
    counts = np.bincount(best, minlength=int(best.max()) + 1)
    order = np.argsort(-counts, kind="stable")
    relabel = np.empty_like(order)
    relabel[order] = np.arange(order.size)
    labels = relabel[best]
    return labels


def _diagonal_mixture_em(X: np.ndarray, K: int, rng: np.random.Generator,
                         iterations: int = 200) -> Tuple[float, np.ndarray]:
    """EM for a K-component Gaussian mixture with diagonal covariances from a k-means++
    start; the log-likelihood and the responsibilities (n, K)."""
    n, q = X.shape
    centers = [X[rng.integers(n)]]
    for _ in range(1, K):
        d2 = np.min(np.sum((X[:, None, :] - np.array(centers)[None]) ** 2, axis=2), axis=1)
        total = d2.sum()
        centers.append(X[rng.choice(n, p=d2 / total)] if total > 0 else X[rng.integers(n)])
    mean = np.array(centers)
    var = np.ones((K, q))
    weight = np.full(K, 1.0 / K)
    floor = 1e-4
    previous = -np.inf
    loglik = -np.inf
    resp = np.full((n, K), 1.0 / K)
    for _ in range(iterations):
        log_p = (np.log(weight)[None] - 0.5 * np.sum(np.log(2 * np.pi * var), axis=1)[None]
                 - 0.5 * np.sum((X[:, None, :] - mean[None]) ** 2 / var[None], axis=2))
        top = log_p.max(axis=1, keepdims=True)
        log_norm = top[:, 0] + np.log(np.sum(np.exp(log_p - top), axis=1))
        loglik = float(np.sum(log_norm))
        resp = np.exp(log_p - log_norm[:, None])
        mass = resp.sum(axis=0)
        if np.any(mass < 2.0):
            return -np.inf, resp          # a component with (almost) no particles
        weight = mass / n
        mean = (resp.T @ X) / mass[:, None]
        var = (resp.T @ (X * X)) / mass[:, None] - mean ** 2
        var = np.maximum(var, floor)
        if loglik - previous < 1e-8 * n:
            break
        previous = loglik
    return loglik, resp


class ModeMixture(NamedTuple):
    """A Gaussian per mode in a chart at its centre (see the module docstring).

    ``centers`` (K, d) points of the set; ``bases`` (K, d, k) orthonormal tangent bases U
    (zero on fixed coordinates); ``normals`` (K, m, d) the equality Jacobians J(c) (on the
    free coordinates); ``means`` (K, k) and ``chols`` (K, k, k) the Gaussians of the chart
    coordinates v; ``log_weights`` (K,) the mixture's; ``sizes`` (K,) the particles each
    was fitted on.
    """

    centers: np.ndarray
    bases: np.ndarray
    normals: np.ndarray
    means: np.ndarray
    chols: np.ndarray
    log_weights: np.ndarray
    sizes: np.ndarray

    @property
    def num_modes(self) -> int:
        return int(self.centers.shape[0])


def _free_mask(target, d: int) -> np.ndarray:
    from .exact import free_coordinates
    free = free_coordinates(target)
    return np.ones(d) if free is None else free


def fit_modes(target, X: np.ndarray, labels: np.ndarray, inflation: float = 1.25,
              min_members: int = 2) -> Optional[ModeMixture]:
    """The mixture of one Gaussian per mode of ``labels`` with at least ``min_members``
    particles, or None when fewer than two modes qualify.

    Component c is centred at the mode's particle nearest its mean; its chart coordinates
    are the members' ``v = U^T (x - c)``, whose covariance, shrunk toward its mean variance
    by k / (size + k) (a mode of few particles in many directions) and inflated by
    ``inflation`` (a proposal a little wider than the mode keeps the weights p / Q
    bounded), is the component's. The mixture weights are half the modes' shares of the
    particles and half uniform, so a mode the particles under-fill is still proposed.
    """
    X = np.asarray(X, float)
    n, d = X.shape
    modes = [c for c in np.unique(labels) if np.sum(labels == c) >= min_members]
    if len(modes) < 2:
        return None
    free = _free_mask(target, d)
    free_idx = np.flatnonzero(free > 0)
    m = int(target.num_equalities)
    centers, members = [], []
    for c in modes:
        rows = np.flatnonzero(labels == c)
        mean = X[rows].mean(axis=0)
        centers.append(X[rows[np.argmin(np.sum((X[rows] - mean) ** 2, axis=1))]])
        members.append(rows)
    centers = np.array(centers)
    K = centers.shape[0]
    if m:
        _, J = target.equalities(centers)
        J = J * free
        Jf = J[:, :, free_idx]
        _, s, Vt = np.linalg.svd(Jf, full_matrices=True)
        if np.any(s[:, -1] <= 1e-10 * np.maximum(s[:, 0], 1e-300)):
            return None           # a rank-deficient constraint Jacobian at a centre
        null = np.swapaxes(Vt[:, m:, :], 1, 2)           # (K, df, k)
    else:
        J = np.zeros((K, 0, d))
        null = np.broadcast_to(np.eye(free_idx.size), (K, free_idx.size, free_idx.size))
    k = null.shape[2]
    if k == 0:
        return None
    bases = np.zeros((K, d, k))
    bases[:, free_idx, :] = null
    means = np.zeros((K, k))
    chols = np.zeros((K, k, k))
    sizes = np.zeros(K)
    for i, rows in enumerate(members):
        V = (X[rows] - centers[i]) @ bases[i]
        means[i] = V.mean(axis=0)
        S = np.atleast_2d(np.cov(V.T, bias=False)) if rows.size > 1 else np.zeros((k, k))
        level = max(float(np.trace(S)) / k, 1e-12)
        shrink = k / (rows.size + k)
        S = (1.0 - shrink) * S + shrink * level * np.eye(k)
        S = inflation ** 2 * (S + 1e-10 * level * np.eye(k))
        chols[i] = np.linalg.cholesky(S)
        sizes[i] = rows.size
    share = sizes / sizes.sum()
    log_weights = np.log(0.5 * share + 0.5 / K)
    return ModeMixture(centers, bases, J, means, chols, log_weights, sizes)


# ------------------------------------------------------------------ drawing and density
def _gaussian_log_density(V: np.ndarray, mean: np.ndarray, chol: np.ndarray) -> np.ndarray:
    """log N(V; mean, L L^T) for rows V (n, k) of one component."""
    k = mean.shape[-1]
    # A k x k inverse once beats a triangular solve's per-call overhead at these sizes.
    W = (V - mean) @ np.linalg.inv(chol).T if k else V[:, :0]
    return (-0.5 * np.sum(W * W, axis=-1) - np.sum(np.log(np.diag(chol)))
            - 0.5 * k * np.log(2.0 * np.pi))


def _per_component(matrices: np.ndarray, comp: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """``matrices[comp[i]] @ vectors[i]`` for every row, one product per component, so no
    (n, d, k) stack of each row's matrix is formed."""
    out = np.empty((vectors.shape[0], matrices.shape[1]))
    for c in np.unique(comp):
        rows = comp == c
        out[rows] = vectors[rows] @ matrices[c].T
    return out


def _from_charts(mixture: ModeMixture, comp: np.ndarray, V: np.ndarray) -> np.ndarray:
    """The points with chart coordinates ``V`` (n, k) in the components ``comp`` (n,)."""
    return mixture.centers[comp] + _per_component(mixture.bases, comp, V)


def sample_modes(target, mixture: ModeMixture, num: int, rng: np.random.Generator,
                 projection_tolerance: float = 1e-10, max_newton: int = 30
                 ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``num`` draws of the mixture: the points (num, d), whether each reached the set (its
    projection converged), and the component each came from."""
    from .exact import project_along_normals
    K, d, k = mixture.bases.shape
    weights = np.exp(mixture.log_weights - mixture.log_weights.max())
    comp = rng.choice(K, size=num, p=weights / weights.sum())
    xi = rng.standard_normal((num, k))
    Y0 = _from_charts(mixture, comp, mixture.means[comp] + _per_component(
        mixture.chols, comp, xi))
    if mixture.normals.shape[1] == 0:
        return Y0, np.ones(num, dtype=bool), comp
    # Full Newton, not the chord iteration: a jump's projection starts far from the set,
    # where the chord steps can overshoot onto another sheet or stall.
    Y, ok = project_along_normals(target.equalities, Y0, mixture.normals[comp],
                                  projection_tolerance, max_newton)
    return Y, ok, comp


def log_mode_density(target, mixture: ModeMixture, Z: np.ndarray,
                     jacobian: Optional[np.ndarray] = None,
                     source: Optional[np.ndarray] = None,
                     projection_tolerance: float = 1e-10,
                     max_newton: int = 30) -> Tuple[np.ndarray, np.ndarray]:
    """log Q(z) (n,) of points on the set, and the mode of each (the component with the
    largest term). ``jacobian`` (n, m, d): the equality Jacobian at ``Z`` (evaluated here
    when None); ``source`` (n,): the component each point was drawn from, whose chart needs
    no root check there."""
    from .exact import project_along_normals
    Z = np.asarray(Z, float)
    n, d = Z.shape
    K, _, k = mixture.bases.shape
    m = mixture.normals.shape[1]
    V = np.empty((n, K, k))
    terms = np.empty((n, K))
    for c in range(K):
        V[:, c] = (Z - mixture.centers[c]) @ mixture.bases[c]
        terms[:, c] = mixture.log_weights[c] + _gaussian_log_density(
            V[:, c], mixture.means[c], mixture.chols[c])
    # On an affine set the projection's root is unique and the chart is an isometry.
    if m and not target.linear_equalities:
        free = _free_mask(target, d)
        if jacobian is None:
            _, jacobian = target.equalities(Z)
        Jz = jacobian * free
        best = np.max(terms, axis=1)
        check = terms >= best[:, None] - _NEGLIGIBLE
        if source is not None:
            check[np.arange(n), source] = False
        rows, comps = np.nonzero(check)
        if rows.size:
            Y0 = _from_charts(mixture, comps, V[rows, comps])
            back, ok = project_along_normals(target.equalities, Y0, mixture.normals[comps],
                                             projection_tolerance, max_newton)
            scale = 1.0 + np.max(np.abs(Z[rows]), axis=1)
            hit = ok & (np.max(np.abs(back - Z[rows]), axis=1) <= 1e-6 * scale)
            terms[rows[~hit], comps[~hit]] = -np.inf
        # The chart's surface factor at every point and component still in the sum.
        live = np.isfinite(terms)
        rows, comps = np.nonzero(live)
        if rows.size:
            U = mixture.bases[comps]                              # (p, d, k)
            Nt = np.swapaxes(mixture.normals[comps], 1, 2)        # (p, d, m)
            Jp = Jz[rows]                                         # (p, m, d)
            JN = Jp @ Nt                                          # (p, m, m)
            JU = Jp @ U                                           # (p, m, k)
            try:
                D = U - Nt @ np.linalg.solve(JN, JU)
                sign, logdet = np.linalg.slogdet(np.swapaxes(D, 1, 2) @ D)
            except np.linalg.LinAlgError:
                sign, logdet = np.zeros(rows.size), np.zeros(rows.size)
            bad = ~(sign > 0) | ~np.isfinite(logdet)
            terms[rows, comps] = np.where(bad, -np.inf, terms[rows, comps] - 0.5 * logdet)
    top = np.max(terms, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        total = top + np.log(np.sum(np.exp(terms - np.where(np.isfinite(top), top, 0.0)[:, None]),
                                    axis=1))
    total = np.where(np.isfinite(top), total, -np.inf)
    return total, np.argmax(terms, axis=1)


# ---------------------------------------------------------------------------- the jumps
class JumpInfo(NamedTuple):
    """One jump of every particle: accepted (n,), the proposals' log importance weights
    log(exp(-alpha f(y)) / Q(y)) (n,) (-inf outside the set), and each proposal's mode."""

    accepted: np.ndarray
    log_weights: np.ndarray
    modes: np.ndarray


def jump(target, state, mixture: ModeMixture, log_q: np.ndarray, alpha: float,
         rng: np.random.Generator, active: Optional[np.ndarray] = None,
         projection_tolerance: float = 1e-10, max_newton: int = 30):
    """One independence Metropolis-Hastings jump of every particle with proposal ``mixture``.

    ``state`` is an ``exact.ChainState``; ``log_q`` (n,) holds log Q at its particles (from
    :func:`log_mode_density`). Returns the new state, the new ``log_q`` and a
    :class:`JumpInfo`. A particle where Q is 0 (outside every chart) never jumps; a
    proposal whose projection fails, or outside the support, is rejected.
    """
    from .exact import _put, _rejected_point, _take
    X, P = state.X, state.point
    n, d = X.shape
    m = P.equalities.shape[1]
    Y, ok, comp = sample_modes(target, mixture, n, rng, projection_tolerance, max_newton)
    log_u = np.log(rng.uniform(size=n))
    if active is not None:
        ok &= np.asarray(active, dtype=bool)
    point = (target.point if P.gradient is not None or target.point_without_gradient is None
             else target.point_without_gradient)
    # Most jumps are rejected: without an equality chart to check, the proposals' values
    # come first, derivatives only for the accepted.
    cheap = target.values is not None and (m == 0 or target.linear_equalities)
    cost_y = np.full(n, np.inf)
    Q = None
    rows = np.flatnonzero(ok)
    if rows.size and cheap:
        cost_y[rows], allowed = target.values(Y[rows])
        ok[rows] &= allowed
    elif rows.size:
        Q = _put(_rejected_point(n, d, m, P.gradient is not None), rows, point(Y[rows]))
        ok &= Q.allowed
        cost_y = Q.cost
    log_qy = np.full(n, -np.inf)
    modes_y = np.full(n, -1)
    rows = np.flatnonzero(ok)
    if rows.size:
        log_qy[rows], modes_y[rows] = log_mode_density(
            target, mixture, Y[rows], Q.jacobian[rows] if m and Q is not None else None,
            comp[rows], projection_tolerance, max_newton)
    ok &= np.isfinite(log_qy)
    with np.errstate(invalid="ignore", over="ignore"):
        log_w = np.where(ok, -alpha * cost_y - log_qy, -np.inf)
        log_ratio = np.where(ok, -alpha * (cost_y - P.cost) + log_q - log_qy, -np.inf)
    accept = ok & np.isfinite(log_q) & (log_u < log_ratio)
    if accept.any() and Q is None:
        Q = _put(_rejected_point(n, d, m, P.gradient is not None), accept,
                 point(Y[accept]))
    X_new = np.where(accept[:, None], Y, X)
    P_new = _put(P, accept, _take(Q, accept)) if accept.any() else P
    log_q = np.where(accept, log_qy, log_q)
    return (state._replace(X=X_new, point=P_new), log_q,
            JumpInfo(accept, log_w, np.where(ok, modes_y, -1)))


# ---------------------------------------------------------------------------- the check
class ModeCheck(NamedTuple):
    """The modes' weights: the particles' share of each mode against its mass estimated
    from independent importance draws of the mixture.

    ``shares`` and ``masses`` (K,); ``errors`` (K,) their difference in combined standard
    errors (the share's binomial one and the self-normalised estimate's); ``effective_size``
    the importance weights' (sum w)^2 / sum w^2; ``acceptance`` the jumps' acceptance rate
    (NaN when none were made); ``trusted`` when every error is below :data:`MODE_LIMIT` and
    the weights are enough to tell (effective size at least ``min_effective``)."""

    num_modes: int
    shares: np.ndarray
    masses: np.ndarray
    errors: np.ndarray
    effective_size: float
    acceptance: float
    trusted: bool
    reasons: Tuple[str, ...]


def mode_check(modes: np.ndarray, log_weights: np.ndarray, proposal_modes: np.ndarray,
               num_modes: int, acceptance: float = float("nan"),
               min_effective: float = 20.0) -> ModeCheck:
    """:class:`ModeCheck` of particles in ``modes`` (n,) against importance draws with log
    weights ``log_weights`` (T,) (-inf outside the set) whose modes are ``proposal_modes``
    (T,)."""
    modes = np.asarray(modes)
    n = modes.size
    shares = np.bincount(modes[modes >= 0], minlength=num_modes)[:num_modes] / max(n, 1)
    log_weights = np.asarray(log_weights, float)
    finite = np.isfinite(log_weights)
    if not finite.any():
        return ModeCheck(num_modes, shares, np.full(num_modes, np.nan),
                         np.full(num_modes, np.nan), 0.0, acceptance, False,
                         ("no jump proposal reached the set: the modes' weights are "
                          "unchecked",))
    w = np.exp(log_weights[finite] - log_weights[finite].max())
    labels = np.asarray(proposal_modes)[finite]
    total = w.sum()
    effective = float(total ** 2 / np.sum(w * w))
    one_hot = labels[:, None] == np.arange(num_modes)[None, :]
    masses = (w[:, None] * one_hot).sum(axis=0) / total
    var_mass = np.sum((w[:, None] * (one_hot - masses[None])) ** 2, axis=0) / total ** 2
    var_share = shares * (1.0 - shares) / max(n, 1)
    floor = 0.25 / max(n, 1) ** 2          # a mode empty in both has no error
    errors = np.abs(shares - masses) / np.sqrt(var_mass + var_share + floor)
    reasons = []
    if effective < min_effective:
        reasons.append(f"the jumps' importance weights are too few to check the modes' "
                       f"weights (effective size {effective:.0f} < {min_effective:.0f})")
    worst = int(np.argmax(errors))
    if errors[worst] > MODE_LIMIT:
        reasons.append(f"mode {worst} holds {shares[worst]:.1%} of the particles but "
                       f"{masses[worst]:.1%} of the mass ({errors[worst]:.1f} standard "
                       "errors)")
    return ModeCheck(num_modes, shares, masses, errors, effective, float(acceptance),
                     not reasons, tuple(reasons))


# ------------------------------------------------------------------------------ the part
@dataclass(frozen=True)
class ModeJumps:
    """The mode jumps of :class:`~drake_svgd.stein.exact.MetropolisMoves`: find the modes
    (:func:`mode_labels`, at most ``max_modes``), fit the mixture (:func:`fit_modes`,
    widened by ``inflation``), and jump after every move while the mixture is held fixed.
    With a single mode there is nothing to jump between and nothing is fitted."""

    inflation: float = 1.25
    max_modes: Optional[int] = None

    def __post_init__(self):
        if not (np.isfinite(self.inflation) and self.inflation >= 1.0):
            raise ValueError(f"`inflation` of ModeJumps must be >= 1, got {self.inflation!r}")
        if self.max_modes is not None and not (isinstance(self.max_modes, int)
                                               and self.max_modes >= 1):
            raise ValueError(f"`max_modes` of ModeJumps must be a positive int, got "
                             f"{self.max_modes!r}")

    def labels(self, X: np.ndarray, free: Optional[np.ndarray] = None) -> np.ndarray:
        return mode_labels(X, free, self.max_modes)

    def fit(self, target, X: np.ndarray, labels: np.ndarray) -> Optional[ModeMixture]:
        return fit_modes(target, X, labels, self.inflation)


def unchecked_modes(num_modes: int) -> ModeCheck:
    """The :class:`ModeCheck` of modes between which no jump was ever accepted: the mixture
    fitted to them proposes nowhere the target allows (a thin or curved set), so their
    weights can be neither moved nor weighed."""
    nan = np.full(num_modes, np.nan)
    return ModeCheck(num_modes, nan, nan, nan, 0.0, 0.0, False,
                     (f"no jump between the {num_modes} modes the particles fill was "
                      "accepted: their weights are unchecked",))
