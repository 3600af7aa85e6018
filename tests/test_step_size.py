"""Tests for drake_svgd.stein.step_size: curvature rule, Armijo, growth, Fixed, Adam, per particle.

The objective in most tests is the 1-D quadratic U(x) = a x^2 / 2 per particle. Along a
direction phi, U(x + eps phi) - U(x) = eps U'(x) phi + (a/2) eps^2 phi^2 exactly, so with
slope = U'(x) phi the curvature test

    change - eps * slope <= 1/2 eps phi^2   <=>   (a/2) eps^2 phi^2 <= (1/2) eps phi^2
                                            <=>   eps <= 1/a,

whatever the sign of the slope. Armijo, change <= c eps slope with 0 < c < 1, can only pass
when slope < 0, since change - c eps slope = (1 - c) eps slope + (a/2) eps^2 phi^2 > 0 for
slope >= 0.
"""
import numpy as np
import pytest

from drake_svgd.stein.problem import Evaluation
from drake_svgd.stein.step_size import (
    Adam,
    BacktrackingLineSearch,
    FixedStep,
    PerParticleLineSearch,
    make_step_rule,
)


def _identity(X):
    return X


def _quadratic(a):
    a = np.asarray(a, float)

    def objective(X, indices=None):
        aa = a if indices is None else a[indices]
        return 0.5 * aa * X[:, 0] ** 2, None

    def gradient(X):
        return a[:, None] * X if a.ndim else a * X

    return objective, gradient


def _shared_step(rule, state, X, phi, a):
    objective, gradient = _quadratic(a)
    base, _ = objective(X)
    slope = float(np.sum(gradient(X) * phi))
    return rule.step(state, X, phi, objective, base, slope, float(np.sum(phi * phi)), _identity)


@pytest.mark.parametrize("a", [0.5, 3.0, 40.0])
def test_curvature_rule_accepts_exactly_when_eps_at_most_one_over_a(a):
    # One trial (max_trials = 1), growth 1: the step tried is exactly initial_step.
    X = np.array([[1.3]])
    phi = -a * X  # plain gradient descent
    for eps, expected in [(0.99 / a, True), (1.01 / a, False), (0.5 / a, True), (2.0 / a, False)]:
        rule = BacktrackingLineSearch(initial_step=eps, growth=1.0, max_trials=1)
        X_new, _, _, info = _shared_step(rule, rule.init(X), X, phi, a)
        assert info.accepted is expected, (a, eps)
        if expected:
            # x (1 - a eps), and the objective change reported is U(new) - U(old).
            np.testing.assert_allclose(X_new, X * (1 - a * eps), rtol=1e-14)
            assert info.objective_change == pytest.approx(
                0.5 * a * 1.3 ** 2 * ((1 - a * eps) ** 2 - 1), rel=1e-10)
        else:
            assert np.array_equal(X_new, X)
            assert info.step_size == 0.0


def test_backtracking_halves_to_the_first_step_below_one_over_a():
    # a = 3, start at eps = 1: 1 and 1/2 exceed 1/3, 1/4 passes -> 3 trials.
    rule = BacktrackingLineSearch(initial_step=1.0, growth=1.0)
    X = np.array([[1.0], [-2.0]])
    _, _, state, info = _shared_step(rule, rule.init(X), X, -3.0 * X, 3.0)
    assert info.accepted and info.num_trials == 3 and info.step_size == 0.25
    assert state.step_size == 0.25


def test_non_descent_direction_curvature_accepts_and_armijo_fails():
    # The repulsion case: phi is not a descent direction of U. x = 1, a = 3, U'(1) = 3, and
    # phi = +1 (the pull -3 plus a repulsion +4): slope = 3 > 0. The curvature rule needs only
    # eps <= 1/a = 1/3 -> from eps = 1: 1, 1/2 rejected, 1/4 accepted (order 1/a). Armijo
    # can never pass with slope > 0 (see module docstring): all 40 trials fail and the
    # particles stay put.
    X = np.array([[1.0]])
    phi = np.array([[1.0]])
    curvature = BacktrackingLineSearch(initial_step=1.0, growth=1.0)
    X_new, _, _, info = _shared_step(curvature, curvature.init(X), X, phi, 3.0)
    assert info.accepted and info.step_size == 0.25 and info.num_trials == 3
    np.testing.assert_allclose(X_new, [[1.25]])
    armijo = BacktrackingLineSearch(initial_step=1.0, growth=1.0, acceptance="armijo")
    X_new, payload, _, info = _shared_step(armijo, armijo.init(X), X, phi, 3.0)
    assert not info.accepted and info.num_trials == 40 and info.step_size == 0.0
    assert np.array_equal(X_new, X) and payload is None
    # With a descent direction both rules accept the same first step.
    X_new, _, _, info = _shared_step(armijo, armijo.init(X), X, -3.0 * X, 3.0)
    assert info.accepted and info.step_size == 0.5


def test_step_grows_after_acceptance_and_is_capped():
    # a = 1 (accept eps <= 1), initial 0.1, growth 2: init stores 0.05, so the steps tried
    # first are 0.1, 0.2, 0.4, 0.8, then 1.6 (rejected) -> 0.8, and again 1.6 -> 0.8.
    rule = BacktrackingLineSearch(initial_step=0.1, growth=2.0)
    X = np.array([[1.0]])
    state = rule.init(X)
    sizes = []
    for _ in range(6):
        X, _, state, info = _shared_step(rule, state, X, -X, 1.0)
        sizes.append(info.step_size)
    np.testing.assert_allclose(sizes, [0.1, 0.2, 0.4, 0.8, 0.8, 0.8], rtol=1e-14)
    # max_step caps the trial: 0.1, then 0.2 -> 0.15, then 0.3 -> 0.15.
    rule = BacktrackingLineSearch(initial_step=0.1, growth=2.0, max_step=0.15)
    X = np.array([[1.0]])
    state = rule.init(X)
    sizes = []
    for _ in range(3):
        X, _, state, info = _shared_step(rule, state, X, -X, 1.0)
        sizes.append(info.step_size)
    assert sizes == [0.1, 0.15, 0.15]


def test_particle_cap_cuts_a_fast_particles_move_to_the_spread_and_keeps_the_others():
    # A linear objective U_i = c . x_i (no curvature: every size passes the test), phi = -c
    # for three particles and -100 c for a fourth. At eps = 0.1 the slow ones move 0.1, the
    # fast one would move 10; with particle_cap = 1 it moves the particles' RMS spread.
    c = np.array([1.0, 0.0])

    def objective(X, indices=None):
        return X @ c, None

    X = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    phi = -np.tile(c, (4, 1))
    phi[3] *= 100.0
    slope = phi @ c
    norm = np.zeros(4)
    spread = np.sqrt(np.mean(np.sum((X - X.mean(axis=0)) ** 2, axis=1)))
    for cap, fast in ((None, 10.0), (1.0, spread)):
        rule = BacktrackingLineSearch(initial_step=0.1, growth=1.0, particle_cap=cap)
        X_new, _, _, info = rule.step(rule.init(X), X, phi, objective, objective(X)[0],
                                      slope, norm, _identity)
        assert info.accepted and info.num_trials == 1
        moves = np.linalg.norm(X_new - X, axis=1)
        np.testing.assert_allclose(moves, [0.1, 0.1, 0.1, fast], rtol=1e-12)
    with pytest.raises(ValueError, match="particle_cap"):
        BacktrackingLineSearch(particle_cap=0.0)


def test_non_finite_objective_is_rejected():
    # U = x^2 / 2 inside |x| < 1.2, inf (or nan) outside. From x = 1 along phi = +1 the
    # step eps is accepted only when 1 + eps < 1.2 and eps <= 1 (curvature):
    # eps = 1, 1/2, 1/4 give 2, 1.5, 1.25 -> non-finite; 1/8 -> 1.125 accepted.
    for bad in (np.inf, np.nan):
        def objective(X, bad=bad):
            return np.where(np.abs(X[:, 0]) < 1.2, 0.5 * X[:, 0] ** 2, bad), None

        rule = BacktrackingLineSearch(initial_step=1.0, growth=1.0)
        X = np.array([[1.0]])
        X_new, _, _, info = rule.step(rule.init(X), X, np.ones((1, 1)), objective,
                                      np.array([0.5]), 1.0, 1.0, _identity)
        assert info.accepted and info.step_size == 0.125 and info.num_trials == 4
        np.testing.assert_allclose(X_new, [[1.125]])


def test_trial_points_are_projected():
    rule = BacktrackingLineSearch(initial_step=0.5, growth=1.0)
    X = np.array([[0.8]])
    objective, _ = _quadratic(0.1)
    X_new, _, _, info = rule.step(rule.init(X), X, np.ones((1, 1)), objective,
                                  objective(X)[0], 0.08, 1.0, lambda Z: np.minimum(Z, 1.0))
    assert info.accepted and X_new[0, 0] == 1.0


def test_line_search_parameter_validation():
    with pytest.raises(ValueError, match="`acceptance` must be 'curvature' or 'armijo'"):
        BacktrackingLineSearch(acceptance="wolfe")
    with pytest.raises(ValueError, match="line search needs 0 < shrink < 1"):
        BacktrackingLineSearch(shrink=1.5)
    with pytest.raises(ValueError, match="unknown `step_rule` 'newton'"):
        make_step_rule("newton")
    with pytest.raises(ValueError, match="bad parameters for `step_rule` 'fixed'"):
        make_step_rule("fixed", growth=2.0)
    with pytest.raises(ValueError, match="`step_size` must be positive"):
        FixedStep(0.0)
    with pytest.raises(ValueError, match="`step_size` must be positive"):
        Adam(-1.0)


def test_fixed_step_moves_by_eps_phi_and_projects():
    rule = FixedStep(0.25)
    X = np.array([[0.0, 1.0], [2.0, -1.0]])
    phi = np.array([[1.0, 2.0], [-4.0, 8.0]])
    X_new, _, state, info = rule.step(rule.init(X), X, phi, None, None, 0.0, 0.0, _identity)
    np.testing.assert_allclose(X_new, [[0.25, 1.5], [1.0, 1.0]], rtol=1e-14)
    assert info.accepted and info.step_size == 0.25 and state.step_size == 0.25
    X_new, _, _, _ = rule.step(state, X, phi, None, None, 0.0, 0.0,
                               lambda Z: np.clip(Z, -1.0, 1.2))
    np.testing.assert_allclose(X_new, [[0.25, 1.2], [1.0, 1.0]], rtol=1e-14)


def test_adam_first_step_is_step_size_times_sign():
    # t = 1: m = (1 - b1) phi, v = (1 - b2) phi^2, bias-corrected m_hat = phi, v_hat = phi^2:
    # the move is lr phi / (|phi| + 1e-8) = lr sign(phi) up to lr 1e-8 / |phi| (< 1e-9 here).
    rule = Adam(step_size=0.01)
    X = np.zeros((2, 3))
    phi = np.array([[5.0, -0.1, 30.0], [-2.0, 0.5, -1e3]])
    X_new, _, state, info = rule.step(rule.init(X), X, phi, None, None, 0.0, 0.0, _identity)
    np.testing.assert_allclose(X_new, 0.01 * np.sign(phi), rtol=1e-6)
    assert state.t == 1 and info.accepted
    # Second step with the same phi: m_hat = phi and v_hat = phi^2 again -> same move.
    X2, _, state, _ = rule.step(state, X_new, phi, None, None, 0.0, 0.0, _identity)
    np.testing.assert_allclose(X2 - X_new, 0.01 * np.sign(phi), rtol=1e-6)
    assert state.t == 2



def test_adam_block_normalisation_normalises_each_block_of_each_particle():
    # blocks = (2, 1), t = 1: m_hat = phi and v_hat = the mean square of phi over each block,
    # so the move is rate * phi / rms(block) (eps = 1e-12 is negligible here).
    # Particle 0, phi = (3, 4, 12): block (3, 4) has rms sqrt((9 + 16) / 2) = 5 / sqrt(2),
    #   move = 0.1 * (3, 4) * sqrt(2) / 5 = 0.1 sqrt(2) (0.6, 0.8); block (12,) -> 0.1 * 1.
    # Particle 1, phi = (0, -2, -0.5): rms(0, -2) = sqrt(2) -> 0.1 (0, -sqrt(2)); (-0.5) -> -0.1.
    # One norm per particle instead: rms(3, 4, 12) = sqrt(169 / 3) = 13 / sqrt(3), so the
    # big third coordinate shrinks particle 0's first block to 0.1 sqrt(3) (3, 4) / 13.
    rule = Adam(step_size=0.1, normalisation="block", blocks=(2, 1), eps=1e-12)
    X = np.zeros((2, 3))
    phi = np.array([[3.0, 4.0, 12.0], [0.0, -2.0, -0.5]])
    state = rule.init(X)
    assert state.v.shape == (2, 2)
    X_new, _, state, _ = rule.step(state, X, phi, None, None, 0.0, 0.0, _identity)
    r2 = np.sqrt(2.0)
    expected = 0.1 * np.array([[0.6 * r2, 0.8 * r2, 1.0], [0.0, -r2, -1.0]])
    np.testing.assert_allclose(X_new, expected, rtol=1e-10)
    one_norm = Adam(step_size=0.1, normalisation="particle", eps=1e-12)
    X_one, _, _, _ = one_norm.step(one_norm.init(X), X, phi, None, None, 0.0, 0.0, _identity)
    np.testing.assert_allclose(X_one[0], 0.1 * np.sqrt(3.0) * phi[0] / 13.0, rtol=1e-10)
    assert abs(X_one[0, 0] - X_new[0, 0]) > 0.04   # 0.0400 vs 0.0849
    # Second step with the same phi: m_hat = phi, v_hat the same block means -> same move.
    X2, _, state, _ = rule.step(state, X_new, phi, None, None, 0.0, 0.0, _identity)
    np.testing.assert_allclose(X2 - X_new, expected, rtol=1e-10)


def test_adam_block_normalisation_applies_the_scale_before_the_norm():
    # d = scale * phi = (3, 8, 3e6) and (-1e-3, 0, -6): the position block moves by
    # 0.1 d / rms(d_block) however big the third coordinate (one norm per particle would
    # scale particle 0's first block by 0.1 / rms(d) ~ 6e-8).
    rule = Adam(step_size=0.1, normalisation="block", blocks=(2, 1), scale=[1.0, 2.0, 3.0],
                eps=1e-12)
    phi = np.array([[3.0, 4.0, 1e6], [-1e-3, 0.0, -2.0]])
    X_new, _, _, _ = rule.step(rule.init(np.zeros((2, 3))), np.zeros((2, 3)), phi, None, None,
                               0.0, 0.0, _identity)
    d = phi * [1.0, 2.0, 3.0]
    rms = np.sqrt(np.mean(d[:, :2] ** 2, axis=1, keepdims=True))
    # rtol: eps = 1e-12 against an rms of 7e-4 in particle 1 is 1.4e-9.
    np.testing.assert_allclose(X_new[:, :2], 0.1 * d[:, :2] / rms, rtol=1e-8)
    np.testing.assert_allclose(X_new[:, 2], 0.1 * np.sign(d[:, 2]), rtol=1e-9)


def test_adam_block_normalisation_bad_input_raises():
    with pytest.raises(ValueError, match=r"`blocks` \(3, 3\) cover 6 coordinates; the "
                                         "particles have 5"):
        Adam(normalisation="block", blocks=(3, 3)).init(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="`blocks` must be positive sizes; received"):
        Adam(normalisation="block", blocks=(3, 0))
    with pytest.raises(ValueError, match="`blocks` must be positive sizes; received"):
        Adam(normalisation="block", blocks=())
    with pytest.raises(ValueError, match="`blocks` goes with .* normalisation='block'; "
                                         "received normalisation='block', blocks=None"):
        Adam(normalisation="block")
    with pytest.raises(ValueError, match="received normalisation='particle', blocks=\\(3, 3\\)"):
        Adam(normalisation="particle", blocks=(3, 3))
    with pytest.raises(ValueError, match="`normalisation` must be 'coordinate' or 'particle', "
                                         "or 'block' with `blocks`; received 'global'"):
        Adam(normalisation="global")
    with pytest.raises(ValueError, match="`scale` has 2 entries; the particles have 3"):
        Adam(normalisation="block", blocks=(2, 1), scale=[1.0, 1.0]).init(np.zeros((2, 3)))
    rule = make_step_rule("adam", normalisation="block", blocks=(2, 1))
    assert rule.init(np.zeros((4, 3))).v.shape == (4, 2)

def test_per_particle_line_search_gives_each_particle_its_own_step():
    # Two particles, U_i = a_i x_i^2 / 2, phi_i = -a_i x_i, start eps = 1 (growth 1).
    # a_0 = 0.8: 1 <= 1/0.8 -> accepted at trial 1, eps_0 = 1.
    # a_1 = 10:  1, 1/2, 1/4, 1/8 > 1/10, 1/16 passes -> eps_1 = 1/16 after 5 trials.
    a = np.array([0.8, 10.0])
    objective, gradient = _quadratic(a)
    X = np.array([[1.0], [1.0]])
    phi = -gradient(X)
    rule = PerParticleLineSearch(initial_step=1.0, growth=1.0)
    base, _ = objective(X)
    calls = []

    def recording(Z, indices):
        calls.append(np.array(indices))
        return objective(Z, indices)

    X_new, _, state, info = rule.step(
        rule.init(X), X, phi, recording, base, np.sum(gradient(X) * phi, axis=1),
        np.sum(phi * phi, axis=1), _identity)
    np.testing.assert_allclose(state.step_size, [1.0, 1.0 / 16], rtol=1e-14)
    np.testing.assert_allclose(X_new[:, 0], [1 - 0.8, 1 - 10 / 16], rtol=1e-14)
    assert info.accepted and info.num_trials == 5
    # Only the pending particle is re-evaluated after the first trial.
    assert [c.tolist() for c in calls] == [[0, 1], [1], [1], [1], [1]]
    # The shared rule on the same problem takes one step for both, set by the stiff one.
    shared = BacktrackingLineSearch(initial_step=1.0, growth=1.0)
    _, _, _, info = shared.step(shared.init(X), X, phi, objective, base,
                                float(np.sum(gradient(X) * phi)), float(np.sum(phi * phi)),
                                _identity)
    # Sum test: (0.8 * 0.64 + 10 * 100) eps^2 / 2 <= (0.64 + 100) eps / 2
    # -> eps <= 100.64 / 1000.512 ~ 0.1006 -> first power of 1/2 below: 1/16.
    assert info.step_size == 1.0 / 16


def test_per_particle_line_search_leaves_a_hopeless_particle_in_place():
    # Particle 1 has a non-finite objective at every trial point: it stays put, and the
    # other particle still moves.
    def objective(Z, indices):
        values = 0.5 * Z[:, 0] ** 2
        return np.where(indices == 1, np.inf, values), None

    X = np.array([[1.0], [1.0]])
    phi = -X
    rule = PerParticleLineSearch(initial_step=0.5, growth=1.0, max_trials=5)
    X_new, payload, _, info = rule.step(
        rule.init(X), X, phi, objective, 0.5 * X[:, 0] ** 2, np.array([-1.0, -1.0]),
        np.array([1.0, 1.0]), _identity)
    np.testing.assert_allclose(X_new, [[0.5], [1.0]])
    assert info.accepted and payload is None     # the objective gave no payload


def test_per_particle_payload_rows_come_from_each_particles_accepted_trial():
    # U_i = a_i x_i^2 / 2 as above (particle 0 accepted at trial 1, particle 1 at trial 5);
    # the payload is an Evaluation whose cost records the trial point, so each row of the
    # assembled payload must equal that particle's accepted point. A particle with a
    # non-finite objective everywhere (2) is not covered: its row is NaN.
    a = np.array([0.8, 10.0, 1.0])
    objective, gradient = _quadratic(a)

    def with_payload(Z, indices):
        values, _ = objective(Z, indices)
        values = np.where(indices == 2, np.inf, values)
        return values, Evaluation(cost=Z[:, 0].copy(), equalities=np.zeros((Z.shape[0], 0)),
                                  inequalities=np.zeros((Z.shape[0], 0)),
                                  cost_gradient=np.ones((Z.shape[0], 1)) * indices[:, None])

    X = np.ones((3, 1))
    phi = -gradient(X)
    rule = PerParticleLineSearch(initial_step=1.0, growth=1.0, max_trials=6)
    base, _ = objective(X)
    X_new, payload, _, info = rule.step(
        rule.init(X), X, phi, with_payload, base, np.sum(gradient(X) * phi, axis=1),
        np.sum(phi * phi, axis=1), _identity)
    assert info.accepted
    np.testing.assert_array_equal(payload.cost[:2], X_new[:2, 0])
    np.testing.assert_array_equal(payload.cost_gradient[:2, 0], [0.0, 1.0])
    assert np.isnan(payload.cost[2]) and X_new[2, 0] == 1.0


def test_rejected_step_keeps_the_step_size_it_started_from():
    # Step 1: a non-finite objective everywhere -> rejected, particles stay put. Step 2 on
    # U = x^2 / 2 (accepts eps <= 1) must start again from initial_step (the state init
    # gave), not from the last trial of step 1 (0.1 / 2^39 ~ 2e-13: before the fix every
    # later step started there and rounding noise could reject it again).
    def hopeless(X, indices=None):
        return np.full(X.shape[0], np.inf), None

    X = np.array([[1.0]])
    rule = BacktrackingLineSearch(initial_step=0.1, growth=2.0)
    state = rule.init(X)
    X_new, payload, after, info = rule.step(state, X, -X, hopeless, np.array([0.5]), -1.0,
                                            1.0, _identity)
    assert not info.accepted and payload is None and after == state
    np.testing.assert_array_equal(X_new, X)
    _, _, _, info = _shared_step(rule, after, X, -X, 1.0)
    assert info.accepted and info.step_size == rule.initial_step and info.num_trials == 1


def test_per_particle_rejection_keeps_that_particles_step_size():
    # Particle 1 is hopeless in step 1 (non-finite at every trial); it keeps its incoming
    # step size while particle 0's grows. In step 2 (U_i = x_i^2 / 2 for both) particle 1
    # starts again from initial_step (before the fix: from ~1e-14).
    def objective(Z, indices):
        return np.where(indices == 1, np.inf, 0.5 * Z[:, 0] ** 2), None

    X = np.array([[1.0], [1.0]])
    rule = PerParticleLineSearch(initial_step=0.1, growth=2.0)
    state = rule.init(X)
    base = 0.5 * X[:, 0] ** 2
    X_start = X
    X, _, state, _ = rule.step(state, X, -X, objective, base, -np.ones(2), np.ones(2),
                               _identity)
    assert (X != X_start)[:, 0].tolist() == [True, False]
    np.testing.assert_array_equal(state.step_size, [rule.initial_step, rule.initial_step / 2])
    quadratic, _ = _quadratic(np.ones(2))
    base, _ = quadratic(X)
    X_next, _, state, _ = rule.step(state, X, -X, quadratic, base, -X[:, 0] ** 2,
                                    X[:, 0] ** 2, _identity)
    assert np.all(X_next != X)
    np.testing.assert_array_equal(state.step_size,
                                  [2 * rule.initial_step, rule.initial_step])


# ------------------------------------------------------------ Adam with a rate schedule
def test_adam_annealed_rate_schedule_by_hand():
    rule = Adam(eps=1e-12, step_size=1e-2, final_step_size=1e-6, anneal_start=10, anneal_steps=4)
    # Held at 1e-2 up to step 10; then 1e-2 * (1e-4)^(k/4): one decade per step; then 1e-6.
    assert rule.rate(1) == pytest.approx(1e-2) and rule.rate(10) == pytest.approx(1e-2)
    assert rule.rate(11) == pytest.approx(1e-3) and rule.rate(13) == pytest.approx(1e-5)
    assert rule.rate(14) == pytest.approx(1e-6) and rule.rate(1000) == pytest.approx(1e-6)


def test_adam_annealed_first_step_moves_each_coordinate_by_the_rate():
    # Step 1: m_hat = phi, v_hat = phi^2, so the move is rate * sign(phi) per coordinate
    # (Adam's normalisation), whatever the size of phi.
    rule = Adam(eps=1e-12, step_size=0.1, final_step_size=0.01, anneal_start=5, anneal_steps=5)
    X = np.zeros((2, 3))
    phi = np.array([[1e3, -2.0, 1e-3], [-5.0, 7.0, 0.0]])
    state = rule.init(X)
    X_new, _, state, info = rule.step(state, X, phi, None, None, 0.0, 0.0, lambda Z: Z)
    expected = 0.1 * np.sign(phi)
    np.testing.assert_allclose(X_new, expected, atol=1e-9)
    assert info.accepted and info.step_size == pytest.approx(0.1) and state.t == 1
    # The projection it is given is applied.
    X_clip, _, _, _ = rule.step(rule.init(X), X, phi, None, None, 0.0, 0.0,
                                lambda Z: np.clip(Z, -0.05, 0.05))
    assert np.abs(X_clip).max() <= 0.05


def _noisy_quadratic_error(rule, stiffness, noise, steps=500):
    rng = np.random.default_rng(0)
    X = np.full((20, 2), 1.0)
    state = rule.init(X)
    for _ in range(steps):
        phi = -stiffness * X + noise * rng.standard_normal(X.shape)
        X, _, state, _ = rule.step(state, X, phi, None, None, 0.0, 0.0, lambda Z: Z)
    return np.abs(X).max()


@pytest.mark.parametrize("stiffness, noise", [(1.0, 0.1), (100.0, 1.0), (1e4, 1.0)])
def test_annealing_beats_a_constant_rate_on_a_noisy_quadratic(stiffness, noise):
    # Minimise stiffness |x|^2 / 2 from gradients with Gaussian noise, same noise sequence
    # for both rules. A constant rate keeps a jitter of about the rate; annealing freezes
    # the particles once rate * stiffness / noise is small, closer to 0. Measured: 3-6x
    # smaller final error over these three regimes; we require 2x.
    annealed = Adam(eps=1e-12, step_size=0.05, final_step_size=1e-6, anneal_start=100,
                            anneal_steps=300)
    constant = Adam(eps=1e-12, step_size=0.05, final_step_size=0.05)
    assert (_noisy_quadratic_error(annealed, stiffness, noise)
            < 0.5 * _noisy_quadratic_error(constant, stiffness, noise))


def test_particle_normalisation_keeps_the_direction_of_each_particle():
    # One second moment per particle: the first step is rate * phi_i / rms(phi_i), so the
    # ratios between a particle's coordinates survive (per-coordinate Adam would give
    # rate * sign(phi)); with a scale the direction is scale * phi.
    rule = Adam(eps=1e-12, step_size=0.1, final_step_size=0.1, normalisation="particle",
                        scale=[1.0, 2.0])
    phi = np.array([[3.0, 4.0], [-1e-3, 0.0]])
    X_new, _, _, _ = rule.step(rule.init(np.zeros((2, 2))), np.zeros((2, 2)), phi, None, None,
                               0.0, 0.0, lambda Z: Z)
    d = phi * [1.0, 2.0]
    expected = 0.1 * d / np.sqrt(np.mean(d * d, axis=1, keepdims=True))
    np.testing.assert_allclose(X_new, expected, rtol=1e-6)  # eps = 1e-12 in the denominator


def test_adam_annealed_bad_input_raises():
    with pytest.raises(ValueError, match="`final_step_size` must not exceed `step_size`"):
        Adam(eps=1e-12, step_size=1e-3, final_step_size=1e-2)
    with pytest.raises(ValueError, match="`step_size` must be positive"):
        Adam(eps=1e-12, step_size=0.0)
    with pytest.raises(ValueError, match="`anneal_steps` must be an int >= 1"):
        Adam(eps=1e-12, anneal_steps=0)
    with pytest.raises(ValueError, match="`normalisation` must be 'coordinate' or 'particle'"):
        Adam(eps=1e-12, normalisation="global")
    with pytest.raises(ValueError, match="`scale` has 2 entries; the particles have 6"):
        Adam(eps=1e-12, scale=[1.0, 1.0]).init(np.zeros((3, 6)))
