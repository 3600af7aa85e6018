"""Modes: finding them, the mixture of charts, jumps between them, and the check of their
weights, on targets whose mode masses are known exactly (``problems.exact_targets``)."""
import numpy as np
import pytest

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.problems.exact_targets import make_exact_target, mode_scores
from drake_svgd.program import ProgramAdapter
from drake_svgd.stein import exact, modes
from drake_svgd.stein.modes import (
    ModeJumps,
    fit_modes,
    jump,
    log_mode_density,
    mode_check,
    mode_labels,
    sample_modes,
)


def _target(name, **parameters):
    target = make_exact_target(name, **parameters)
    prog, x = target.build()
    adapter = ProgramAdapter(prog)
    return target, adapter, exact.target_from_problem(adapter)


# ----------------------------------------------------------------------------- labels
def test_labels_split_separated_blobs_and_keep_one_blob_whole():
    rng = np.random.default_rng(0)
    blobs = np.r_[rng.normal([-3.0, 0.0], 0.5, (200, 2)), rng.normal([3.0, 0.0], 0.5, (100, 2))]
    labels = mode_labels(blobs)
    # The largest mode first; each blob is one mode.
    assert set(labels[:200]) == {0} and set(labels[200:]) == {1}
    np.testing.assert_array_equal(labels, mode_labels(blobs))       # deterministic
    for d in (2, 7, 20):
        assert mode_labels(rng.standard_normal((300, d))).max() == 0
    # Too few particles to tell modes apart: one mode.
    assert mode_labels(blobs[::20]).max() == 0


def test_labels_ignore_fixed_coordinates():
    rng = np.random.default_rng(1)
    X = np.c_[np.r_[rng.normal(-2, 0.3, 150), rng.normal(2, 0.3, 150)], np.full(300, 0.5)]
    free = np.array([1.0, 0.0])
    assert mode_labels(X, free).max() == 1


# ----------------------------------------------------------------- mixture and density
def test_mixture_density_is_the_gaussian_mixture_without_equalities():
    # Two modes of the 2-D double well: the mixture's density at any point is
    # sum_c w_c N(x; m_c, S_c) in the coordinates of its centre (charts are the identity).
    from scipy.stats import multivariate_normal
    target, _, chain = _target("double_well", num_vars=2, alpha=3.0)
    X = target.sample(400, np.random.default_rng(2))
    mixture = fit_modes(chain, X, target.modes(X))
    Z = np.random.default_rng(3).uniform(-2, 2, (50, 2))
    expected = np.log(sum(np.exp(mixture.log_weights[c]) * multivariate_normal(
        mixture.centers[c] + mixture.means[c], mixture.chols[c] @ mixture.chols[c].T).pdf(Z)
        for c in range(mixture.num_modes)))
    got, _ = log_mode_density(chain, mixture, Z)
    np.testing.assert_allclose(got, expected, rtol=1e-10)


@pytest.mark.parametrize("name", ["hyperbola_arcs", "acrobot_distance"])
def test_importance_weights_of_the_chart_mixture_reproduce_the_exact_law(name):
    # On a curved equality set the chart density carries the surface factor and the root
    # check; the self-normalised importance estimate of E_p[x] and of the arcs' masses from
    # 20000 mixture draws must match the quadrature within 4 standard errors (without the
    # surface factor the hyperbola's masses are off by ~15 standard errors).
    target, _, chain = _target(name)
    X = target.sample(300, np.random.default_rng(4))
    mixture = fit_modes(chain, X, target.modes(X))
    rng = np.random.default_rng(5)
    Y, ok, comp = sample_modes(chain, mixture, 20000, rng)
    point = chain.point(Y[ok])
    keep = point.allowed
    Y, comp = Y[ok][keep], comp[ok][keep]
    log_q, _ = log_mode_density(chain, mixture, Y, point.jacobian[keep], comp)
    log_w = -target.alpha * point.cost[keep] - log_q
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    for f, exact_value in ((Y[:, 0], target.mean[0]),
                           ((target.modes(Y) == 1).astype(float), target.mode_masses[1])):
        estimate = np.sum(w * f)
        se = np.sqrt(np.sum(w ** 2 * (f - estimate) ** 2))
        assert abs(estimate - exact_value) < 4 * se + 1e-3, (estimate, exact_value, se)


# -------------------------------------------------------------------------------- jumps
def _jumps(target, chain, X, sweeps, seed):
    labels = mode_labels(X)
    mixture = fit_modes(chain, X, labels)
    state = exact.init_chains(chain, X, 0.1)
    log_q, _ = log_mode_density(chain, mixture, X, state.point.jacobian)
    rng = np.random.default_rng(seed)
    accepted = 0.0
    for _ in range(sweeps):
        state, log_q, info = jump(chain, state, mixture, log_q, target.alpha, rng)
        accepted += info.accepted.mean()
    return state.X, accepted / sweeps


def test_jumps_keep_exact_draws_and_move_a_wrong_split_to_the_masses():
    # 300 particles of the 2-D double well at alpha = 3 (mass 0.146 in x1 > 0). Jumps
    # alone (no local moves) leave exact draws exact: the share stays within 3 binomial
    # standard errors (0.02). From a set with half the particles in each well, 30 jump
    # sweeps (acceptance about 0.5) bring the share there too.
    target, _, chain = _target("double_well", num_vars=2, alpha=3.0)
    X = target.sample(300, np.random.default_rng(6))
    moved, rate = _jumps(target, chain, X, 20, 7)
    assert rate > 0.2
    assert mode_scores(target, moved)["errors"].max() < 3.0
    both = np.r_[X[target.modes(X) == 0][:150], X[target.modes(X) == 1]]
    both = np.r_[both, target.sample(2000, np.random.default_rng(8))]
    wrong = np.r_[both[target.modes(both) == 0][:150], both[target.modes(both) == 1][:150]]
    assert mode_scores(target, wrong)["errors"].max() > 10.0
    fixed, _ = _jumps(target, chain, wrong, 30, 9)
    assert mode_scores(target, fixed)["errors"].max() < 3.0


# ------------------------------------------------------------------------------- check
def test_mode_check_passes_exact_shares_and_names_a_wrong_one():
    rng = np.random.default_rng(10)
    # Importance draws of a two-mode law with masses 0.3 / 0.7 (weights 1: draws from it).
    proposal_modes = (rng.uniform(size=4000) < 0.7).astype(int)
    log_w = np.zeros(4000)
    right = (rng.uniform(size=300) < 0.7).astype(int)
    assert mode_check(right, log_w, proposal_modes, 2).trusted
    wrong = (rng.uniform(size=300) < 0.5).astype(int)
    check = mode_check(wrong, log_w, proposal_modes, 2, acceptance=0.4)
    assert not check.trusted and "of the particles but" in check.reasons[0]
    # Weights too few to tell: not a pass.
    few = mode_check(right, np.r_[0.0, np.full(3999, -50.0)], proposal_modes, 2)
    assert not few.trusted and "too few" in few.reasons[0]


@pytest.mark.parametrize("name, parameters", [
    ("double_well", {"num_vars": 2, "alpha": 3.0}), ("three_modes", {}),
    ("acrobot_reach", {})])
def test_the_moves_check_passes_exact_draws_and_fails_a_wrong_split(name, parameters):
    # The check of a result without the Metropolis finish: 20 exact moves (with the jumps)
    # from the particles. Exact draws pass; exact draws of each mode in equal shares (the
    # uniform start's split: 5.4 binomial standard errors off for the arm, 17 for the
    # others) fail: on the modes' weights, or on the drift of the moments the jumps make
    # to correct them.
    target, adapter, _ = _target(name, **parameters)
    X = target.sample(300, np.random.default_rng(11))
    _, report = exact.MetropolisMoves(alpha=target.alpha, num_moves=20)(
        adapter, X, 1e-6, np.random.default_rng(12))
    assert report["start_trust"].trusted, report["start_trust"].reasons
    pool = target.sample(20000, np.random.default_rng(13))
    labels = target.modes(pool)
    K = target.mode_masses.size
    wrong = np.concatenate([pool[labels == k][:300 // K] for k in range(K)])
    _, report = exact.MetropolisMoves(alpha=target.alpha, num_moves=20)(
        adapter, wrong, 1e-6, np.random.default_rng(12))
    trust = report["start_trust"]
    assert not trust.trusted
    assert any("of the mass" in r or "drifted" in r for r in trust.reasons), trust.reasons


def test_mode_jumps_part_validates():
    with pytest.raises(ValueError, match="`inflation` of ModeJumps must be >= 1"):
        ModeJumps(inflation=0.5)
    with pytest.raises(ValueError, match="`max_modes` of ModeJumps must be a positive int"):
        ModeJumps(max_modes=0)
    assert modes.unchecked_modes(3).trusted is False


# ----------------------------------------------------------------------- the default
@pytest.mark.parametrize("name, parameters", [
    ("double_well", {"num_vars": 2, "alpha": 3.0}), ("hyperbola_arcs", {}),
    ("acrobot_distance", {})])
def test_the_default_puts_each_mode_at_its_mass(name, parameters):
    # SvgdOptions(num_particles, alpha, seed) only, n = 300, seeds 0 and 1 pooled (600
    # particles): the share of each mode within 3 standard errors of the exact mass. The
    # uniform start's split is off by 4 (arcs) to 16 (double well) standard errors without
    # the jumps.
    target = make_exact_target(name, **parameters)
    shares = []
    for seed in (0, 1):
        prog, x = target.build()
        result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=300,
                                                            alpha=target.alpha, seed=seed))
        assert result.feasible.all()
        shares.append(mode_scores(target, result.GetParticles(x))["shares"])
    pooled = np.mean(shares, axis=0)
    se = np.sqrt(target.mode_masses * (1 - target.mode_masses) / 600)
    assert np.all(np.abs(pooled - target.mode_masses) < 3 * se), (pooled, target.mode_masses)
