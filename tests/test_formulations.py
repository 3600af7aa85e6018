"""Tests for drake_svgd.stein.formulations: values, derivatives, updates and pooling.

Residual convention: h == 0 and g <= 0 are satisfied. Hand-derived values carry their working.
"""
import numpy as np
import pytest

from drake_svgd.stein.formulations import (
    FORMULATIONS,
    POOLINGS,
    AugmentedLagrangian,
    LogBarrier,
    PerAlpha,
    QuadraticPenalty,
    RelaxedLogBarrier,
    make_formulation,
)


def _random_params(formulation, rng, n, m_h, m_g):
    """Parameters away from their initial values so every term is exercised."""
    params = formulation.init(n, m_h, m_g)
    if isinstance(formulation, AugmentedLagrangian):
        gamma = np.where(rng.random((n, m_g)) < 0.5, 0.0, rng.uniform(0.1, 2.0, (n, m_g)))
        return params._replace(lam=rng.normal(size=(n, m_h)), gamma=gamma,
                               c=rng.uniform(0.5, 3.0, (n, 1)), d=rng.uniform(0.5, 3.0, (n, 1)))
    if isinstance(formulation, QuadraticPenalty):
        return params._replace(c=rng.uniform(0.5, 3.0, (n, 1)), d=rng.uniform(0.5, 3.0, (n, 1)))
    return params._replace(mu=rng.uniform(0.2, 2.0, (n, 1)), c=rng.uniform(0.5, 3.0, (n, 1)))


def _residuals_away_from_kinks(rng, n, m, barrier, delta=None):
    """Random g; no entry within 1e-3 of a kink (0 for penalties, -delta for the relaxed one)."""
    if barrier:
        g = -rng.uniform(0.05, 2.0, (n, m))
    else:
        g = rng.normal(size=(n, m))
        g = np.where(np.abs(g) < 1e-3, 0.5, g)
    if delta is not None:
        g = rng.uniform(-2.0, 0.5, (n, m))
        g = np.where(np.abs(g + delta) < 1e-3, -0.5, g)
    return g


@pytest.mark.parametrize("name", sorted(FORMULATIONS))
def test_derivatives_match_finite_differences(name):
    rng = np.random.default_rng(0)
    n, m_h, m_g = 4, 2, 3
    formulation = make_formulation(name)
    params = _random_params(formulation, rng, n, m_h, m_g)
    delta = params.delta if name == "relaxed_log_barrier" else None
    h = rng.normal(size=(n, m_h))
    g = _residuals_away_from_kinks(rng, n, m_g, barrier=name == "log_barrier",
                                   delta=None if delta is None else 0.1)
    L, dL_dh, dL_dg = formulation.evaluate(params, h, g)
    assert L.shape == (n,) and dL_dh.shape == (n, m_h) and dL_dg.shape == (n, m_g)
    step = 1e-6
    for k in range(m_h):
        e = np.zeros(m_h)
        e[k] = step
        fd = (formulation.evaluate(params, h + e, g)[0]
              - formulation.evaluate(params, h - e, g)[0]) / (2 * step)
        np.testing.assert_allclose(dL_dh[:, k], fd, rtol=1e-6, atol=1e-7)
    for k in range(m_g):
        e = np.zeros(m_g)
        e[k] = step
        fd = (formulation.evaluate(params, h, g + e)[0]
              - formulation.evaluate(params, h, g - e)[0]) / (2 * step)
        np.testing.assert_allclose(dL_dg[:, k], fd, rtol=1e-6, atol=1e-7)


def test_augmented_lagrangian_hand_value():
    # lam = (1, -2), gamma = (0, 3, 0), c = 2, d = 5; h = (0.5, 1), g = (-1, -0.5, 0.2).
    # lam.h = 0.5 - 2 = -1.5;  c sum h^2 = 2 * 1.25 = 2.5;  gamma.g = -1.5;
    # active rows: g1 (gamma > 0) and g2 (g > 0), not g0: d (0.25 + 0.04) = 1.45.
    # L = -1.5 + 2.5 - 1.5 + 1.45 = 0.95.
    # dL/dh = lam + 2 c h = (1 + 2, -2 + 4) = (3, 2);
    # dL/dg = gamma + 2 d g_active = (0, 3 - 5, 2) = (0, -2, 2).
    al = AugmentedLagrangian()
    params = al.init(1, 2, 3)._replace(lam=np.array([[1.0, -2.0]]),
                                       gamma=np.array([[0.0, 3.0, 0.0]]),
                                       c=np.array([[2.0]]), d=np.array([[5.0]]))
    L, dL_dh, dL_dg = al.evaluate(params, np.array([[0.5, 1.0]]), np.array([[-1.0, -0.5, 0.2]]))
    np.testing.assert_allclose(L, [0.95], rtol=1e-14)
    np.testing.assert_allclose(dL_dh, [[3.0, 2.0]], rtol=1e-14)
    np.testing.assert_allclose(dL_dg, [[0.0, -2.0, 2.0]], rtol=1e-14)


def test_quadratic_penalty_hand_value():
    # c = d = 1 (initial): h = (0.5, -2) -> 4.25; g = (-1, 0.5) -> max(g, 0)^2 = 0.25.
    # L = 4.5; dL/dh = 2 h = (1, -4); dL/dg = 2 max(g, 0) = (0, 1).
    qp = QuadraticPenalty()
    L, dL_dh, dL_dg = qp.evaluate(qp.init(1, 2, 2), np.array([[0.5, -2.0]]),
                                  np.array([[-1.0, 0.5]]))
    np.testing.assert_allclose(L, [4.5], rtol=1e-14)
    np.testing.assert_allclose(dL_dh, [[1.0, -4.0]], rtol=1e-14)
    np.testing.assert_allclose(dL_dg, [[0.0, 1.0]], rtol=1e-14)


def test_log_barrier_hand_value():
    # mu = 2, c = 3: g = (-1, -e): -log 1 - log e = -1, so mu * (-1) = -2; h = (1,): 3.
    # L = 1. dL/dg = mu * (-1/g) = (2, 2/e); dL/dh = 2 c h = 6.
    lb = LogBarrier()
    params = lb.init(1, 1, 2)._replace(mu=np.array([[2.0]]), c=np.array([[3.0]]))
    L, dL_dh, dL_dg = lb.evaluate(params, np.array([[1.0]]), np.array([[-1.0, -np.e]]))
    np.testing.assert_allclose(L, [1.0], rtol=1e-14)
    np.testing.assert_allclose(dL_dh, [[6.0]], rtol=1e-14)
    np.testing.assert_allclose(dL_dg, [[2.0, 2.0 / np.e]], rtol=1e-14)


def test_relaxed_log_barrier_hand_value():
    # delta = 0.1 (initial), mu = 1. g0 = -1 (far): -log 1 = 0, slope -1/g = 1.
    # g1 = 0 (near): t = (0 + 0.2) / 0.1 = 2: 1/2 (4 - 1) - log 0.1 = 1.5 + log 10,
    # slope t / delta = 20.  L = 1.5 + log 10.
    rlb = RelaxedLogBarrier()
    L, _, dL_dg = rlb.evaluate(rlb.init(1, 0, 2), np.zeros((1, 0)), np.array([[-1.0, 0.0]]))
    np.testing.assert_allclose(L, [1.5 + np.log(10.0)], rtol=1e-14)
    np.testing.assert_allclose(dL_dg, [[1.0, 20.0]], rtol=1e-14)


@pytest.mark.parametrize("delta", [0.1, 1e-3])
def test_relaxed_log_barrier_continuous_in_value_and_slope_at_minus_delta(delta):
    # Just inside (far branch) and just beyond (quadratic branch) g = -delta: both the value
    # -log(delta) and the slope 1/delta agree to O(step) on the two sides.
    rlb = RelaxedLogBarrier(initial_delta=delta)
    params = rlb.init(1, 0, 1)
    tiny = 1e-9 * delta
    g = np.array([[-delta - tiny], [-delta + tiny]])
    L, _, dL_dg = rlb.evaluate(params._replace(mu=np.ones((2, 1)), c=np.ones((2, 1)),
                                               delta=np.full((2, 1), delta)),
                               np.zeros((2, 0)), g)
    np.testing.assert_allclose(L, -np.log(delta), rtol=1e-8)
    np.testing.assert_allclose(dL_dg[:, 0], 1.0 / delta, rtol=1e-7)
    # Convex on both sides: the slope keeps growing past the switch.
    _, _, slope_beyond = rlb.evaluate(params, np.zeros((1, 0)), np.array([[0.5]]))
    assert slope_beyond[0, 0] > 1.0 / delta


def test_log_barrier_is_infinite_outside_and_on_the_boundary():
    lb = LogBarrier()
    g = np.array([[-0.5, 0.0], [-0.5, 0.3], [-0.5, -0.1]])
    L, _, dL_dg = lb.evaluate(lb.init(3, 0, 2), np.zeros((3, 0)), g)
    assert np.isinf(L[0]) and L[0] > 0
    assert np.isinf(L[1]) and L[1] > 0
    assert np.isfinite(L[2])
    # -log(0.5) - log(0.1) = log 20.
    assert L[2] == pytest.approx(np.log(20.0), rel=1e-14)
    assert np.isinf(dL_dg[1, 1])


def test_augmented_lagrangian_outer_update_per_particle():
    # Q method: one set per particle, nothing pooled.
    # lam' = lam + 2 c h; gamma' = max(gamma + 2 d g, 0); c, d *= 4.
    al = AugmentedLagrangian(initial_penalty=1.0, penalty_growth=4.0, max_penalty=10.0)
    params = al.init(2, 1, 2)._replace(lam=np.array([[0.5], [-1.0]]),
                                       gamma=np.array([[1.0, 0.0], [2.0, 0.5]]))
    h = np.array([[0.25], [1.0]])
    g = np.array([[-1.0, 0.3], [0.5, -0.1]])
    new = al.update(params, h, g)
    np.testing.assert_allclose(new.lam, [[0.5 + 0.5], [-1.0 + 2.0]], rtol=1e-14)
    # gamma: row 0: max(1 - 2, 0) = 0, max(0 + 0.6, 0) = 0.6; row 1: 2 + 1 = 3, 0.5 - 0.2 = 0.3.
    np.testing.assert_allclose(new.gamma, [[0.0, 0.6], [3.0, 0.3]], rtol=1e-14)
    np.testing.assert_allclose(new.c, 4.0)
    np.testing.assert_allclose(new.d, 4.0)
    # Growth is capped at max_penalty: 4 -> 16 capped at 10, and stays at 10.
    newer = al.update(new, h, g)
    np.testing.assert_allclose(newer.c, 10.0)
    np.testing.assert_allclose(al.update(newer, h, g).d, 10.0)
    # The caller's params are not changed.
    np.testing.assert_allclose(params.lam, [[0.5], [-1.0]])


def test_quadratic_penalty_and_barrier_updates():
    qp = QuadraticPenalty(initial_penalty=2.0, penalty_growth=3.0, max_penalty=10.0)
    p = qp.update(qp.init(1, 1, 1), None, None)
    np.testing.assert_allclose([p.c[0, 0], p.d[0, 0]], [6.0, 6.0])
    p = qp.update(p, None, None)
    np.testing.assert_allclose([p.c[0, 0], p.d[0, 0]], [10.0, 10.0])
    # Barrier: mu *= 0.3, floored at min_barrier; delta *= 0.5, floored at min_delta.
    rlb = RelaxedLogBarrier(initial_barrier=1.0, barrier_decay=0.3, min_barrier=0.05,
                            initial_delta=0.1, delta_decay=0.5, min_delta=0.03)
    p = rlb.update(rlb.init(1, 0, 1), None, None)
    np.testing.assert_allclose([p.mu[0, 0], p.delta[0, 0], p.c[0, 0]], [0.3, 0.05, 4.0])
    p = rlb.update(rlb.update(p, None, None), None, None)
    np.testing.assert_allclose([p.mu[0, 0], p.delta[0, 0]], [0.05, 0.03])


def test_min_pooling_picks_the_least_violating_particle():
    # Shared set (p method), three particles, initial lam = gamma = 0, c = d = 1.
    # Equality candidates 2 c h = 2 h; least |h| is particle 1 (|h| = 0.1): lam = -0.2.
    # Inequality candidates 2 d g; least g is particle 2 (g = 0.4): gamma = 0.8.
    al = AugmentedLagrangian()
    params = al.init(1, 1, 1)
    h = np.array([[0.5], [-0.1], [2.0]])
    g = np.array([[1.0], [3.0], [0.4]])
    new = al.update(params, h, g)
    np.testing.assert_allclose(new.lam, [[-0.2]], rtol=1e-14)
    np.testing.assert_allclose(new.gamma, [[0.8]], rtol=1e-14)
    assert new.lam.shape == (1, 1) and new.c.shape == (1, 1)


def test_max_and_mean_pooling():
    # Same residuals as above. max: largest |h| is particle 2 -> lam = 4; largest g is
    # particle 1 -> gamma = 6. mean: lam = 2 (0.5 - 0.1 + 2) / 3 = 1.6,
    # gamma = max(2 (1 + 3 + 0.4) / 3, 0) = 8.8 / 3.
    params = AugmentedLagrangian().init(1, 1, 1)
    h = np.array([[0.5], [-0.1], [2.0]])
    g = np.array([[1.0], [3.0], [0.4]])
    new = AugmentedLagrangian(pooling="max").update(params, h, g)
    np.testing.assert_allclose([new.lam[0, 0], new.gamma[0, 0]], [4.0, 6.0], rtol=1e-14)
    new = AugmentedLagrangian(pooling="mean").update(params, h, g)
    np.testing.assert_allclose([new.lam[0, 0], new.gamma[0, 0]], [1.6, 8.8 / 3], rtol=1e-14)


def test_pooling_is_per_row():
    # Two inequality rows: row 0 least violated by particle 0, row 1 by particle 1.
    al = AugmentedLagrangian()
    g = np.array([[0.1, 2.0], [1.0, 0.3]])
    new = al.update(al.init(1, 0, 2), np.zeros((2, 0)), g)
    np.testing.assert_allclose(new.gamma, [[0.2, 0.6]], rtol=1e-14)


def test_min_pooling_with_one_feasible_particle_makes_the_al_a_quadratic_penalty():
    # The documented p-AL = QP effect: with "min" pooling the shared multiplier is
    # max(min_i(gamma + 2 d g_i), 0) = 0 once any particle has g_i <= 0. With gamma = 0 the
    # AL's inequality term is d [g > 0] g^2 = d max(g, 0)^2, the quadratic penalty with the
    # same d; both start at d = 1 and grow by 4, so they agree after every update.
    al = AugmentedLagrangian(initial_penalty=1.0, penalty_growth=4.0, max_penalty=1e6)
    qp = QuadraticPenalty(initial_penalty=1.0, penalty_growth=4.0, max_penalty=1e6)
    g = np.array([[2.0], [-0.05], [0.7], [5.0]])   # only particle 1 feasible
    h = np.zeros((4, 0))
    pa, pq = al.init(1, 0, 1), qp.init(1, 0, 1)
    for _ in range(6):
        pa, pq = al.update(pa, h, g), qp.update(pq, h, g)
        assert np.array_equal(pa.gamma, [[0.0]])
        La, _, dLa = al.evaluate(pa, h, g)
        Lq, _, dLq = qp.evaluate(pq, h, g)
        np.testing.assert_allclose(La, Lq, rtol=1e-14)
        np.testing.assert_allclose(dLa, dLq, rtol=1e-14)
    assert al.summary(pa)["max_gamma"] == 0.0
    # With "max" pooling the multiplier is not 0 and the AL differs from the penalty.
    pm = AugmentedLagrangian(pooling="max").update(al.init(1, 0, 1), h, g)
    assert pm.gamma[0, 0] == pytest.approx(10.0)


def test_unknown_pooling_raises():
    for cls in (AugmentedLagrangian, QuadraticPenalty, LogBarrier, RelaxedLogBarrier):
        with pytest.raises(ValueError, match="`pooling` must be one of"):
            cls(pooling="median")
    assert POOLINGS == ("min", "max", "mean")


def test_per_alpha_values_resolve_at_the_run_alpha():
    al = AugmentedLagrangian(initial_penalty=PerAlpha(2.0), max_penalty=PerAlpha(100.0))
    at = al.at_alpha(3.0)
    assert (at.initial_penalty, at.penalty_growth, at.max_penalty) == (6.0, 4.0, 300.0)
    assert not isinstance(at.max_penalty, PerAlpha) and at is not al
    # The original keeps its units; a formulation without PerAlpha values is itself.
    assert al.max_penalty == PerAlpha(100.0) and repr(al.max_penalty) == "PerAlpha(100.0)"
    plain = QuadraticPenalty()
    assert plain.at_alpha(3.0) is plain
    assert al.schedule() == {"initial_penalty": PerAlpha(2.0), "penalty_growth": 4.0,
                             "max_penalty": PerAlpha(100.0), "pooling": "min"}


def test_make_formulation_by_name_and_errors():
    assert isinstance(make_formulation("augmented_lagrangian"), AugmentedLagrangian)
    rlb = make_formulation("relaxed_log_barrier", initial_delta=0.2)
    assert rlb.initial_delta == 0.2
    with pytest.raises(ValueError, match="unknown `formulation` 'al'"):
        make_formulation("al")
    with pytest.raises(ValueError, match="bad parameters for `formulation` 'log_barrier'"):
        make_formulation("log_barrier", initial_delta=0.1)
    with pytest.raises(ValueError, match="`initial_penalty` must be positive and finite"):
        make_formulation("quadratic_penalty", initial_penalty=-1.0)
    with pytest.raises(ValueError, match="`barrier_decay` must be positive and finite"):
        make_formulation("log_barrier", barrier_decay=float("nan"))
    with pytest.raises(ValueError, match="parameters given with a `formulation` object"):
        make_formulation(QuadraticPenalty(), initial_penalty=2.0)
    obj = QuadraticPenalty()
    assert make_formulation(obj) is obj


@pytest.mark.parametrize("name", sorted(FORMULATIONS))
def test_init_shapes(name):
    params = make_formulation(name).init(5, 2, 3)
    for array in params:
        assert array.shape[0] == 5
    summary = make_formulation(name).summary(params)
    assert all(np.isfinite(v) for v in summary.values())
