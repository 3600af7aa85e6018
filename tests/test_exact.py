"""Metropolis-adjusted constrained moves (stein/exact.py): they restore the exact law from a
bad start, leave it invariant (detailed balance, stationarity on a curve whose tangent spaces
differ from point to point), never move an infeasible start, and are seeded."""
import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.problems.exact_targets import make_exact_target, moment_scores
from drake_svgd.program import ProgramAdapter
from drake_svgd.stein.exact import (
    MetropolisMoves,
    init_chains,
    log_folded_density,
    metropolis_move,
    project_along_normals,
    reflect_into_box,
    run_chains,
    tangent_part,
    target_from_problem,
)
from drake_svgd.stein.finish import Restore
from drake_svgd.stein.problem import CallbackProblem

TOLERANCE = 1e-6


def _adapter(name, **parameters):
    target = make_exact_target(name, **parameters)
    prog, _ = target.build()
    return target, ProgramAdapter(prog)


def _on_arc(angles):
    return np.c_[np.cos(angles), np.sin(angles)]


def _five_se_moments(target, X, rng):
    """|mean - exact| and |var - exact| per coordinate within 5 standard errors of an i.i.d.
    set of the same size, the standard errors from 100 000 exact draws (of the mean:
    sqrt(var / n); of the variance: sqrt(var((x - mean)^2) / n))."""
    n = X.shape[0]
    E = target.sample(100_000, rng)
    se_mean = np.sqrt(E.var(axis=0) / n)
    se_var = np.sqrt(((E - E.mean(axis=0)) ** 2).var(axis=0) / n)
    np.testing.assert_array_less(np.abs(X.mean(axis=0) - target.mean), 5 * se_mean)
    np.testing.assert_array_less(np.abs(X.var(axis=0) - target.variance), 5 * se_var)


# ------------------------------------------------------------------------ the geometry
def test_tangent_part_and_projection_on_the_unit_circle():
    # At (1, 0) the normal is e_x: the tangent part of (0.3, 0.5) is (0, 0.5); Newton along
    # e_x from (1, 0.5) solves x^2 + 0.25 = 1, x = sqrt(0.75).
    def circle(Z):
        return np.sum(Z ** 2, axis=1, keepdims=True) - 1.0, 2.0 * Z[:, None, :]

    N = circle(np.array([[1.0, 0.0]]))[1]
    np.testing.assert_allclose(tangent_part(N, np.array([[0.3, 0.5]])), [[0.0, 0.5]],
                               atol=1e-15)
    Y, ok = project_along_normals(circle, np.array([[1.0, 0.5]]), N, 1e-12, 30)
    assert ok.all()
    np.testing.assert_allclose(Y, [[np.sqrt(0.75), 0.5]], atol=1e-12)
    # No equalities: the tangent part is the vector itself.
    V = np.array([[0.3, 0.5]])
    np.testing.assert_array_equal(tangent_part(np.zeros((1, 0, 2)), V), V)



def test_chord_projection_reaches_newtons_root_and_refreshes_only_where_slow():
    # On the sphere |z|^2 = 1 from (1, 0, 0) + tangent steps. Short steps (0.05, 0.1): the
    # chord iteration (Newton matrix of the first point kept) contracts fast, so every
    # evaluation after the first asks for values alone. Long ones (up to 0.6): it contracts
    # less than fourfold per iteration, so the matrix is formed again; either way it lands
    # on Newton's root. A step of 2 has no root along the normal (1 + 4 > 1 for every x):
    # both report it, after a few iterations rather than all 30.
    calls = {"jacobian": 0, "values": 0}

    def sphere(Z):
        calls["jacobian"] += 1
        return np.sum(Z ** 2, axis=1, keepdims=True) - 1.0, 2.0 * Z[:, None, :]

    def values(Z):
        calls["values"] += 1
        return np.sum(Z ** 2, axis=1, keepdims=True) - 1.0

    def project(steps, chord):
        start = np.array([[1.0, 0.0, 0.0]]) + np.asarray(steps)
        N = np.tile(np.array([[[2.0, 0.0, 0.0]]]), (len(start), 1, 1))
        calls.update(jacobian=0, values=0)
        return project_along_normals(sphere, start, N, 1e-12, 30, values if chord else None)

    short = [[0.0, 0.05, 0.0], [0.0, 0.0, -0.1]]
    Y_newton, ok_newton = project(short, chord=False)
    Y_chord, ok_chord = project(short, chord=True)
    assert ok_newton.all() and ok_chord.all() and calls["jacobian"] == 1
    np.testing.assert_allclose(Y_chord, Y_newton, atol=1e-11)
    long = [[0.0, 0.3, -0.2], [0.0, -0.6, 0.0], [0.0, 2.0, 0.0]]
    Y_newton, ok_newton = project(long, chord=False)
    Y_chord, ok_chord = project(long, chord=True)
    assert ok_newton.tolist() == ok_chord.tolist() == [True, True, False]
    assert calls["jacobian"] > 1
    np.testing.assert_allclose(Y_chord[:2], Y_newton[:2], atol=1e-11)
    np.testing.assert_allclose(np.sum(Y_chord[:2] ** 2, axis=1), 1.0, atol=1e-12)
    assert calls["jacobian"] + calls["values"] < 30


@pytest.mark.parametrize("with_circle", [True, False])
def test_moves_leave_fixed_variables_alone_and_still_move_the_others(with_circle):
    # x2 is fixed by its bounds (lower = upper = 0.5), as DirectCollocation's initial and
    # final states are. A step along it would leave the box and be rejected every time (the
    # chain would never move); the moves step in the free coordinates only: they accept far
    # from 0 (the steps that maximise the expected squared jump accept 0.17 on the circle,
    # 0.5 for Langevin here), move every particle, and x2 stays 0.5 bit for bit (and the
    # circle holds, with equalities).
    def cost(X):
        return 0.5 * np.sum(X[:, :2] ** 2, axis=1), np.c_[X[:, :2], np.zeros(len(X))]

    def circle(X):
        J = np.zeros((len(X), 1, 3))
        J[:, 0, :2] = 2.0 * X[:, :2]
        return (np.sum(X[:, :2] ** 2, axis=1) - 1.0)[:, None], J

    problem = CallbackProblem(3, cost, equalities=circle if with_circle else None,
                              lower=[-2.0, -2.0, 0.5], upper=[2.0, 2.0, 0.5])
    rng = np.random.default_rng(0)
    angles = rng.uniform(0, 2 * np.pi, 40)
    radius = 1.0 if with_circle else rng.uniform(0.1, 1.5, 40)
    X0 = np.c_[radius * np.cos(angles), radius * np.sin(angles), np.full(40, 0.5)]
    X, report = MetropolisMoves(alpha=1.0, num_moves=20)(problem, X0, TOLERANCE,
                                                         np.random.default_rng(1))
    assert report["proposal"] == ("random_walk" if with_circle else "langevin")
    assert report["acceptance_rate"] > 0.1 and report["num_moved"] == 40
    assert np.all(X[:, 2] == 0.5)
    if with_circle:
        np.testing.assert_allclose(np.sum(X[:, :2] ** 2, axis=1), 1.0, atol=1e-8)


# --------------------------------------------------------- restoring the law from a bad start
def test_moves_restore_the_variance_of_a_collapsed_gaussian_in_d10():
    target, problem = _adapter("gaussian", num_vars=10)
    rng = np.random.default_rng(0)
    X0 = np.sqrt(0.4) * rng.standard_normal((400, 10))
    X, report = MetropolisMoves(alpha=1.0, num_moves=60)(problem, X0, TOLERANCE,
                                              np.random.default_rng(1))
    assert report["proposal"] == "langevin" and report["num_moved"] == 400
    assert 0.3 < report["acceptance_rate"] < 0.8
    # The chains are independent given their i.i.d. starts, and 30 fixed-step Langevin moves
    # at ~0.55 acceptance mix N(0, 0.4 I) to N(0, I) in d = 10 (the variance contracts by a
    # factor per move well below 1), so the 400 final particles are ~i.i.d. exact draws:
    # the mean over 10 coordinates of the variance ratio has sd sqrt(2 / 399 / 10) = 0.022;
    # 0.1 is ~4.5 of them. Before the moves it is 0.4.
    assert moment_scores(target, X0)["variance_ratio"] < 0.45
    assert abs(moment_scores(target, X)["variance_ratio"] - 1.0) < 0.1
    _five_se_moments(target, X, np.random.default_rng(2))


def test_moves_that_have_not_mixed_go_on_until_they_have():
    # Exact draws of N(0, I) in d = 2 and a random walk with a fixed short step (0.15, no
    # burn-in): 20 moves carry a particle about sqrt(20 * 0.15^2 * acceptance) ~ 0.6 per
    # coordinate, a jump ratio ~0.2 < MIXING_LIMIT. Not extended, the check says "did not
    # mix"; by default the same kernel runs on until it has, and the set is still exact.
    target, problem = _adapter("gaussian", num_vars=2)
    X0 = np.random.default_rng(0).standard_normal((300, 2))
    moves = MetropolisMoves(alpha=1.0, num_moves=20, burn_in=0, step_size=0.15,
                            search_step=False, proposal="random_walk")
    _, once = dataclasses.replace(moves, max_sampling_factor=1)(
        problem, X0, TOLERANCE, np.random.default_rng(1))
    assert once["num_extra_moves"] == 0
    assert not once["trust"].trusted
    assert any("did not mix" in r for r in once["trust"].reasons), once["trust"].reasons
    X, more = moves(problem, X0, TOLERANCE, np.random.default_rng(1))
    assert more["num_extra_moves"] in (20, 40, 60)
    assert more["trust"].trusted, more["trust"]
    assert more["trust"].num_moves == 20 + more["num_extra_moves"]
    assert more["chains"].shape == (300, 20 + more["num_extra_moves"], 2)
    _five_se_moments(target, X, np.random.default_rng(2))
    # A step that mixes within the first 20 moves is not extended.
    _, mixed = dataclasses.replace(moves, step_size=1.5)(problem, X0, TOLERANCE,
                                                          np.random.default_rng(1))
    assert mixed["num_extra_moves"] == 0 and mixed["trust"].trusted, mixed["trust"]


@pytest.mark.parametrize("name", ["von_mises_circle", "half_circle_von_mises"])
def test_moves_spread_particles_from_one_arc_over_the_von_mises_law(name):
    target, problem = _adapter(name)
    rng = np.random.default_rng(0)
    X0 = _on_arc(rng.uniform(2.0, 2.5, 300))       # all on one arc, far from the mode at 0
    X, report = MetropolisMoves(alpha=1.0, num_moves=150)(problem, X0, TOLERANCE,
                                               np.random.default_rng(1))
    assert report["proposal"] == "random_walk" and report["num_moved"] == 300
    assert 0.3 < report["acceptance_rate"] < 0.6
    np.testing.assert_allclose(np.linalg.norm(X, axis=1), 1.0, atol=1e-9)
    if name == "half_circle_von_mises":
        assert np.all(X[:, 1] >= 0.0)
    # Independent chains, 75 fixed-step moves each on a 1D curve at ~0.4 acceptance: the
    # final particles are ~i.i.d. exact draws, so the moments are within 5 standard errors
    # of an i.i.d. set of 300 (the start's mean of x1 is ~ -0.5, 4.5 exact sd from E x1).
    _five_se_moments(target, X, np.random.default_rng(2))


def test_moves_restore_the_half_line_exponential_and_its_emd():
    from drake_svgd.diagnostics import mean_emd, noise_floor

    target, problem = _adapter("half_line_exponential")
    X0 = np.full((300, 1), 0.2)                       # all particles at one point
    X, report = MetropolisMoves(alpha=1.0, num_moves=200)(problem, X0, TOLERANCE,
                                               np.random.default_rng(1))
    assert np.all(X >= 0.0) and report["num_moved"] == 300
    _five_se_moments(target, X, np.random.default_rng(2))
    # EMD to 6 exact sets of 300 against the floor (mean EMD between those sets): the
    # floor's own pairs spread by about 35 % around it, and 20 further exact sets of 300
    # score 0.86 floors on average, 1.13 at most; so 1.5 floors; the start scores ~ 7.
    refs = [target.sample(300, np.random.default_rng(10 + k)) for k in range(6)]
    floor = noise_floor(refs)
    assert mean_emd(X0, refs) > 5 * floor
    assert mean_emd(X, refs) < 1.5 * floor


def test_moves_restore_the_plane_and_polytope_gaussians():
    for name in ("plane_gaussian", "polytope_gaussian"):
        target, problem = _adapter(name)
        X0 = np.tile(target.mean, (300, 1))            # collapsed at the mean
        X, report = MetropolisMoves(alpha=1.0, num_moves=150)(problem, X0, TOLERANCE,
                                                   np.random.default_rng(1))
        assert report["num_moved"] == 300
        assert problem.check_satisfied(X, TOLERANCE).all()
        _five_se_moments(target, X, np.random.default_rng(2))


# ------------------------------------------------------------------------ reversibility
ELLIPSE_A, ELLIPSE_KAPPA = 2.0, 1.5


def _ellipse_problem():
    """exp(-kappa x1) on the ellipse x1^2 / a^2 + x2^2 = 1 (w.r.t. arc length): unlike the
    circle, the tangent spaces at the two ends of a move differ in how the chord sits, so
    the forward and reverse proposal densities differ."""
    a, kappa = ELLIPSE_A, ELLIPSE_KAPPA

    def cost(X):
        return kappa * X[:, 0], np.tile([kappa, 0.0], (X.shape[0], 1))

    def ellipse(X):
        h = X[:, :1] ** 2 / a ** 2 + X[:, 1:] ** 2 - 1.0
        return h, np.stack([2 * X[:, 0] / a ** 2, 2 * X[:, 1]], axis=1)[:, None, :]

    return CallbackProblem(2, cost, equalities=ellipse)


def _ellipse_exact(n, rng):
    """By rejection in the parameter theta of (a cos theta, sin theta): the arc-length
    density is |gamma'(theta)| = sqrt(a^2 sin^2 + cos^2) times exp(-kappa a cos theta)."""
    a, kappa = ELLIPSE_A, ELLIPSE_KAPPA
    out, have = [], 0
    while have < n:
        theta = rng.uniform(-np.pi, np.pi, 4 * n)
        weight = np.sqrt(a ** 2 * np.sin(theta) ** 2 + np.cos(theta) ** 2) * np.exp(
            -kappa * a * np.cos(theta))
        keep = rng.uniform(size=theta.size) * a * np.exp(kappa * a) < weight
        out.append(np.c_[a * np.cos(theta[keep]), np.sin(theta[keep])])
        have += int(keep.sum())
    return np.concatenate(out)[:n]


def _ellipse_bin(X, bins=8):
    theta = np.arctan2(X[:, 1], X[:, 0] / ELLIPSE_A)
    return np.minimum(((theta + np.pi) / (2 * np.pi) * bins).astype(int), bins - 1)


def _asymmetry(i, j, bins=8):
    """sum over bin pairs k < l of (C_kl - C_lk)^2 / (C_kl + C_lk) for the transition counts
    C of pairs (x, y): chi-squared with (#pairs with counts) dof when pi(x) K(x, y) is
    symmetric, i.e. the kernel satisfies detailed balance."""
    C = np.zeros((bins, bins))
    np.add.at(C, (i, j), 1)
    k, m = np.triu_indices(bins, 1)
    s = C[k, m] + C[m, k]
    used = s > 0
    return float(np.sum((C[k, m] - C[m, k])[used] ** 2 / s[used])), int(used.sum())


def test_one_move_satisfies_detailed_balance_on_the_ellipse():
    from scipy.stats import chi2

    problem = _ellipse_problem()
    target = target_from_problem(problem)
    X = _ellipse_exact(20_000, np.random.default_rng(0))     # x ~ pi
    state = init_chains(target, X, 1.0)
    new, info = metropolis_move(target, state, 1.0, np.random.default_rng(1))
    assert 0.3 < info.accepted.mean() < 0.8
    moved = info.accepted & (_ellipse_bin(X) != _ellipse_bin(new.X))
    assert moved.sum() > 3000                                # pairs across bins to test
    stat, dof = _asymmetry(_ellipse_bin(X), _ellipse_bin(new.X))
    # Under detailed balance the statistic is chi2(dof): below its 0.999 quantile.
    assert stat < chi2.ppf(0.999, dof)
    # The test has power: a rotation by a quarter bin (which keeps no such balance) fails.
    rotated = np.arctan2(X[:, 1], X[:, 0] / ELLIPSE_A) + 2 * np.pi / 32
    Y = np.c_[ELLIPSE_A * np.cos(rotated), np.sin(rotated)]
    assert _asymmetry(_ellipse_bin(X), _ellipse_bin(Y))[0] > chi2.ppf(0.999, dof)


def test_fixed_step_moves_keep_the_ellipse_law_stationary():
    from scipy.stats import chi2

    problem = _ellipse_problem()
    target = target_from_problem(problem)
    rng = np.random.default_rng(0)
    n, bins = 20_000, 12
    X = _ellipse_exact(n, rng)
    run = run_chains(target, init_chains(target, X, 0.5), 1.0, 20, np.random.default_rng(1))
    expected = np.bincount(_ellipse_bin(_ellipse_exact(400_000, rng), bins), minlength=bins)
    expected = expected / expected.sum() * n
    counts = np.bincount(_ellipse_bin(run.state.X, bins), minlength=bins)
    # Goodness of fit of the 20 000 chains after 20 moves from the exact law: chi2 with
    # 11 dof (the reference histogram's own noise adds 5 %). Leaving out the ratio of the
    # tangent-proposal densities at this step gives 60-80, far above the 0.999 quantile 31.
    assert np.sum((counts - expected) ** 2 / expected) < chi2.ppf(0.999, bins - 1)
    assert run.acceptance > 0.5


WIGGLE = 3.0


def _wiggle_problem():
    """exp(-x1^2 / 2) w.r.t. arc length on the graph x2 = sin(3 x1): a curve whose normals
    turn fast, so a projection along the normals at one end of a move often has another
    solution than the other end (the reverse-projection check's case)."""
    def cost(X):
        return 0.5 * X[:, 0] ** 2, np.c_[X[:, 0], np.zeros(X.shape[0])]

    def graph(X):
        J = np.stack([-WIGGLE * np.cos(WIGGLE * X[:, 0]), np.ones(X.shape[0])], axis=1)
        return X[:, 1:] - np.sin(WIGGLE * X[:, :1]), J[:, None, :]

    return CallbackProblem(2, cost, equalities=graph)


def _wiggle_exact(n, rng):
    """x1 by rejection from N(0, 1) with weight |gamma'(x1)| = sqrt(1 + 9 cos^2(3 x1))."""
    out, have = [], 0
    while have < n:
        x = rng.standard_normal(4 * n)
        weight = np.sqrt(1 + WIGGLE ** 2 * np.cos(WIGGLE * x) ** 2)
        keep = rng.uniform(size=x.size) * np.sqrt(1 + WIGGLE ** 2) < weight
        out.append(np.c_[x[keep], np.sin(WIGGLE * x[keep])])
        have += int(keep.sum())
    return np.concatenate(out)[:n]


def test_the_reverse_check_keeps_the_law_on_a_curve_with_several_projections():
    from scipy.stats import chi2

    target = target_from_problem(_wiggle_problem())
    rng = np.random.default_rng(0)
    n, edges = 20_000, np.linspace(-3, 3, 13)
    X = _wiggle_exact(n, rng)
    run = run_chains(target, init_chains(target, X, 0.5), 1.0, 20, np.random.default_rng(1))
    assert run.num_reverse_rejected > 1000
    reference = _wiggle_exact(400_000, rng)[:, 0]
    inside = np.abs(run.state.X[:, 0]) < 3
    expected = np.histogram(reference, edges)[0] / np.mean(np.abs(reference) < 3)
    expected = expected / expected.sum() * inside.sum()
    counts = np.histogram(run.state.X[:, 0], edges)[0]
    # chi2 with 11 dof (+5 % from the reference's noise) below its 0.999 quantile, 31;
    # accepting the moves the reverse check rejects gives ~210.
    assert np.sum((counts - expected) ** 2 / expected) < chi2.ppf(0.999, len(edges) - 2)


# ------------------------------------------------------------------ feasibility and seeds
def test_infeasible_starts_are_left_where_they_are():
    _, problem = _adapter("half_circle_von_mises")
    rng = np.random.default_rng(0)
    X0 = _on_arc(rng.uniform(0.2, 2.9, 40))
    X0[:5] *= 1.5                                    # off the circle
    X0[5:8] = _on_arc(np.array([-0.5, -1.0, -2.0]))   # below the half-plane
    X0[8] = [np.sqrt(1 - 0.25 * TOLERANCE ** 2), -0.5 * TOLERANCE]   # within the tolerance
    X, report = MetropolisMoves(alpha=1.0, num_moves=20)(problem, X0, TOLERANCE,
                                              np.random.default_rng(1))
    np.testing.assert_array_equal(X[:8], X0[:8])
    assert report["num_infeasible_start"] == 8
    assert report["num_moved"] == 32                  # the feasible starts, the 9th included
    assert problem.check_satisfied(X[8:], TOLERANCE).all()
    # Every start infeasible: nothing moves.
    X, report = MetropolisMoves(alpha=1.0, num_moves=5)(problem, X0[:8], TOLERANCE,
                                             np.random.default_rng(1))
    np.testing.assert_array_equal(X, X0[:8])
    assert report["num_moved"] == 0


def test_moves_are_deterministic_by_seed():
    _, problem = _adapter("von_mises_circle")
    X0 = _on_arc(np.linspace(0, 6, 30))
    part = MetropolisMoves(alpha=1.0, num_moves=10)
    a, _ = part(problem, X0, TOLERANCE, np.random.default_rng(5))
    b, _ = part(problem, X0, TOLERANCE, np.random.default_rng(5))
    c, _ = part(problem, X0, TOLERANCE, np.random.default_rng(6))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_bad_options_are_refused_by_name():
    with pytest.raises(ValueError, match="`proposal` of MetropolisMoves must be one of"):
        MetropolisMoves(proposal="hmc")
    with pytest.raises(ValueError, match=r"`burn_in` of MetropolisMoves must be an int in"):
        MetropolisMoves(num_moves=5, burn_in=6)
    with pytest.raises(ValueError, match="`alpha` of MetropolisMoves must be positive"):
        MetropolisMoves(alpha=0.0)
    with pytest.raises(ValueError, match="`adaptation` of MetropolisMoves must be one of"):
        MetropolisMoves(adaptation="own")
    with pytest.raises(ValueError, match=r"`max_sampling_factor` of MetropolisMoves must be "
                                         r"an int >= 1, got 0"):
        MetropolisMoves(max_sampling_factor=0)
    _, problem = _adapter("von_mises_circle")
    with pytest.raises(ValueError, match="'langevin' is for targets without equality"):
        MetropolisMoves(alpha=1.0, proposal="langevin")(problem, _on_arc(np.zeros(3)),
                                                         TOLERANCE)


# ------------------------------------------------------------------------- the front door
def test_metropolis_moves_as_a_finish_part_of_the_solver():
    target = make_exact_target("von_mises_circle")
    prog, _ = target.build()
    options = SvgdOptions(num_particles=30, alpha=target.alpha, seed=0, max_steps=500,
                          finish=(Restore(), MetropolisMoves(alpha=target.alpha,
                                                             num_moves=40)))
    result = SvgdSolver().Solve(prog, None, options)
    reports = result.restoration["finish"]
    assert [r["name"] for r in reports] == ["restore", "metropolis"]
    assert reports[1]["num_moved"] > 0 and 0.2 < reports[1]["acceptance_rate"] < 0.7
    assert np.all(result.violations <= options.tolerance)
    # Converged and feasible; whether 30 particles passed the check is the check's to say.
    assert result.converged and result.is_success() == result.check.trusted
    again = SvgdSolver().Solve(prog, None, options)
    np.testing.assert_array_equal(result.particles, again.particles)


def test_the_solver_gives_the_moves_its_alpha():
    # Without an alpha of its own the part moves toward the run's target: same particles
    # as with the run's alpha given explicitly; called directly it must be told.
    target = make_exact_target("von_mises_circle")
    prog, _ = target.build()
    base = dict(num_particles=12, alpha=target.alpha, seed=0, max_steps=200)
    implicit = SvgdSolver().Solve(prog, None, SvgdOptions(
        **base, finish=(Restore(), MetropolisMoves(num_moves=10))))
    explicit = SvgdSolver().Solve(prog, None, SvgdOptions(
        **base, finish=(Restore(), MetropolisMoves(alpha=target.alpha, num_moves=10))))
    np.testing.assert_array_equal(implicit.particles, explicit.particles)
    with pytest.raises(ValueError, match=r"MetropolisMoves needs `alpha`"):
        MetropolisMoves(num_moves=1)(ProgramAdapter(prog), implicit.particles, TOLERANCE)


def test_module_does_not_import_pydrake():
    code = ("import sys, drake_svgd.stein.exact; "
            "sys.exit(int(any(m.split('.')[0] == 'pydrake' for m in sys.modules)))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


# ------------------------------------------------------------------- reflection at the box
def test_folded_density_by_hand():
    # N(-0.1, 1) folded at 0 onto [0, inf): at y = 0.2 the points folding there are 0.2 and
    # -0.2, so the density is exp(-0.3^2 / 2) + exp(-0.1^2 / 2) (no upper face).
    Y, M, s = np.array([[0.2]]), np.array([[-0.1]]), np.ones(1)
    got = log_folded_density(Y, M, s, np.zeros(1), np.full(1, np.inf))
    np.testing.assert_allclose(got, np.log(np.exp(-0.045) + np.exp(-0.005)), rtol=1e-14)
    # In [0, 1] the image at the upper face is 2 - 0.2 = 1.8, 1.9 from the mean.
    got = log_folded_density(Y, M, s, np.zeros(1), np.ones(1))
    np.testing.assert_allclose(got, np.log(np.exp(-0.045) + np.exp(-0.005)
                                           + np.exp(-1.9 ** 2 / 2)), rtol=1e-14)
    # One fold only: -0.3 folds to 0.3 in [0, 1]; -1.5 would need a second fold.
    Y, inside = reflect_into_box(np.array([[-0.3], [-1.5], [1.2]]), np.zeros(1), np.ones(1))
    np.testing.assert_allclose(Y[[0, 2], 0], [0.3, 0.8])
    assert inside.tolist() == [True, False, True]


def _box_problem():
    """f = 2 x1 + x2 on [0, 1] x [0, inf): x1 a rate-2 exponential cut at 1, x2 ~ Exp(1);
    the Langevin drift pushes both toward their lower face."""
    def cost(X):
        return 2.0 * X[:, 0] + X[:, 1], np.tile([2.0, 1.0], (X.shape[0], 1))

    return CallbackProblem(2, cost, lower=np.zeros(2), upper=np.array([1.0, np.inf]))


def _box_exact(n, rng):
    u = rng.uniform(size=(n, 2))
    return np.c_[-np.log1p(-u[:, 0] * (1 - np.exp(-2.0))) / 2.0, -np.log1p(-u[:, 1])]


def _box_bins(X):
    return np.minimum((X[:, 0] * 4).astype(int), 3) * 4 + np.minimum(
        (X[:, 1] * 2).astype(int), 3)


def _box_chi2(run_X, rng, n):
    expected = np.bincount(_box_bins(_box_exact(400_000, rng)), minlength=16) / 400_000 * n
    counts = np.bincount(_box_bins(run_X), minlength=16)
    return float(np.sum((counts - expected) ** 2 / expected))


def test_reflected_langevin_moves_keep_a_box_law_stationary(monkeypatch):
    from scipy.stats import chi2

    import drake_svgd.stein.exact as exact

    target = target_from_problem(_box_problem())
    n = 20_000
    X = _box_exact(n, np.random.default_rng(0))
    run = run_chains(target, init_chains(target, X, 0.6), 1.0, 20, np.random.default_rng(1),
                     proposal="langevin")
    assert run.acceptance > 0.5
    # 16 cells, chi2 with 15 dof below its 0.999 quantile (37.7; the reference's own noise
    # adds 5 %).
    assert _box_chi2(run.state.X, np.random.default_rng(2), n) < chi2.ppf(0.999, 15)
    # The test has power: folding without the images' terms in the proposal density
    # (a plain Gaussian ratio) piles particles on the faces and fails it by far.
    monkeypatch.setattr(exact, "log_folded_density", lambda Y, M, s, lower, upper:
                        -np.sum((Y - M) ** 2, axis=1) / (2.0 * s ** 2))
    wrong = run_chains(target, init_chains(target, X, 0.6), 1.0, 20,
                       np.random.default_rng(1), proposal="langevin")
    assert _box_chi2(wrong.state.X, np.random.default_rng(2), n) > 10 * chi2.ppf(0.999, 15)


def test_moves_dissolve_a_pile_on_the_bound_of_the_half_line():
    target, problem = _adapter("half_line_exponential")
    X0 = np.zeros((400, 1))                  # every particle on the face x = 0
    X, report = MetropolisMoves(alpha=1.0, num_moves=50)(problem, X0, TOLERANCE,
                                              np.random.default_rng(1))
    # No spread to take a first step from (0.1 by default); the trial proposals find one
    # of order 1, the scale of Exp(1), within a few doublings.
    assert report["num_step_trials"] <= 8 and 0.5 < report["first_step_size"] < 4.0
    assert np.mean(X[:, 0] <= 1e-6) == 0.0
    # 400 particles: the mean of an i.i.d. Exp(1) set has sd 0.05, so 0.15 is 3 sd; the
    # chains started at 0 add their own correlation.
    assert abs(X.mean() - 1.0) < 0.15


@pytest.mark.parametrize("name, parameters", [
    ("gaussian", {"num_vars": 10}), ("gaussian", {"num_vars": 50}),
    ("half_line_exponential", {}), ("polytope_gaussian", {}), ("plane_gaussian", {}),
    ("von_mises_circle", {}), ("half_circle_von_mises", {})])
def test_exact_draws_keep_their_moments_under_the_moves(name, parameters):
    # What trust_summary() does for a result without the Metropolis finish, on 100 exact
    # draws: the largest drift was 3.1 standard errors (d = 10) against the limit 4, the
    # smallest jump ratio 0.68 against 0.3 (seed 7).
    target, problem = _adapter(name, **parameters)
    X0 = target.sample(100, np.random.default_rng(7))
    _, report = MetropolisMoves(alpha=target.alpha, num_moves=20)(problem, X0, TOLERANCE,
                                                      np.random.default_rng(0))
    assert report["start_trust"].trusted, report["start_trust"].reasons
