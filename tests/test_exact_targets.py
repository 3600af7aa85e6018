"""Exact targets: samplers have the stated moments, programs evaluate to the stated cost."""
import numpy as np
import pytest

from drake_svgd.problems.exact_targets import (
    EXACT_TARGET_NAMES,
    exact_targets,
    make_exact_target,
    moment_scores,
)

TARGETS = exact_targets(gaussian_dims=(2, 10, 100), multimodal=True, stiff=True)
IDS = [t.label for t in TARGETS]
NUM_DRAWS = 40_000


@pytest.mark.parametrize("target", TARGETS, ids=IDS)
def test_sampler_moments_match_the_exact_ones(target):
    # Margin: 5 standard errors, each estimated from the draws themselves (of the mean:
    # sqrt(var / N); of the variance: sqrt(var((x - mean)^2) / N)), so heavy tails (Exp:
    # fourth central moment 9) widen it as they should. Per coordinate the chance of a
    # 5-sigma miss is 6e-7; over the 3 x 100 + ~20 coordinates tested, below 3e-4.
    X = target.sample(NUM_DRAWS, np.random.default_rng(0))
    assert X.shape == (NUM_DRAWS, target.num_vars)
    mean, var = X.mean(axis=0), X.var(axis=0)
    se_mean = np.sqrt(var / NUM_DRAWS)
    se_var = np.sqrt(((X - mean) ** 2).var(axis=0) / NUM_DRAWS)
    assert np.all(np.abs(mean - target.mean) < 5 * se_mean)
    assert np.all(np.abs(var - target.variance) < 5 * se_var)


@pytest.mark.parametrize("target", TARGETS, ids=IDS)
def test_sampler_is_deterministic_by_seed(target):
    a = target.sample(50, np.random.default_rng(3))
    b = target.sample(50, np.random.default_rng(3))
    assert np.array_equal(a, b)


@pytest.mark.parametrize("target", TARGETS, ids=IDS)
def test_program_cost_equals_the_formula_and_exact_draws_are_feasible(target):
    prog, x = target.build()
    assert x.size == target.num_vars
    Z = target.sample(20, np.random.default_rng(1))
    for z in Z:
        value = sum(float(np.sum(prog.EvalBinding(c, z))) for c in prog.GetAllCosts())
        assert value == pytest.approx(target.cost(z[None])[0], rel=1e-12, abs=1e-12)
        assert prog.CheckSatisfied(prog.GetAllConstraints(), z, 1e-9)


def test_program_cost_at_a_hand_point():
    # f at x = (1, 2): gaussian |x|^2/2 = 2.5; polytope |x - (1/2, 1/2)|^2/2 = (1/4 + 9/4)/2
    # = 1.25; von Mises -2 x1 = -2.
    point = np.array([1.0, 2.0])
    for name, kwargs, expected in [("gaussian", {"num_vars": 2}, 2.5),
                                   ("polytope_gaussian", {}, 1.25),
                                   ("von_mises_circle", {}, -2.0),
                                   ("half_circle_von_mises", {}, -2.0)]:
        prog, _ = make_exact_target(name, **kwargs).build()
        value = sum(float(np.sum(prog.EvalBinding(c, point))) for c in prog.GetAllCosts())
        assert value == pytest.approx(expected, rel=1e-14)


def test_exact_draws_lie_on_their_sets():
    rng = np.random.default_rng(2)
    plane = make_exact_target("plane_gaussian").sample(1000, rng)
    np.testing.assert_allclose(plane.sum(axis=1), 1.0, atol=1e-12)
    arc = make_exact_target("half_circle_von_mises").sample(1000, rng)
    np.testing.assert_allclose(np.hypot(arc[:, 0], arc[:, 1]), 1.0, atol=1e-12)
    assert np.all(arc[:, 1] >= 0.0)
    assert np.all(make_exact_target("half_line_exponential").sample(1000, rng) >= 0.0)


def test_polytope_quadrature_moments_are_symmetric_and_plane_formula_holds():
    # The triangle and the centre (1/2, 1/2) are symmetric under x1 <-> x2.
    poly = make_exact_target("polytope_gaussian")
    assert poly.mean[0] == pytest.approx(poly.mean[1], rel=1e-9)
    assert poly.variance[0] == pytest.approx(poly.variance[1], rel=1e-9)
    plane = make_exact_target("plane_gaussian")
    np.testing.assert_allclose(plane.mean, [1 / 3] * 3, rtol=1e-14)       # A^T (A A^T)^-1 b
    np.testing.assert_allclose(plane.variance, [2 / 3] * 3, rtol=1e-14)   # 1 - 1/3


def test_moment_scores():
    target = make_exact_target("gaussian", num_vars=2)
    X = np.array([[1.0, 1.0], [-1.0, -1.0], [1.0, 1.0], [-1.0, -1.0]]) * 0.5 + 0.1
    # var of +-0.5 = 0.25 per coordinate; mean 0.1 = 0.1 exact standard deviations.
    scores = moment_scores(target, X)
    assert scores["variance_ratio"] == pytest.approx(0.25)
    assert scores["mean_error"] == pytest.approx(0.1)


def test_names_and_bad_input():
    assert {t.name for t in TARGETS} == set(EXACT_TARGET_NAMES)
    with pytest.raises(ValueError, match=r"unknown exact target 'cauchy'; known: "):
        make_exact_target("cauchy")
    with pytest.raises(ValueError, match=r"`num_vars` of the gaussian target must be a "
                                         r"positive int, got 0"):
        make_exact_target("gaussian", num_vars=0)
