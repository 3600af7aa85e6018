"""The default on stiff targets with an exact answer: ``SvgdOptions(num_particles, alpha,
seed)`` and nothing else, judged against the noise exact draws of the same size have."""
import numpy as np
import pytest

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.problems.exact_targets import direction_scores, make_exact_target


def _pooled(target, sets):
    ratios = np.mean([direction_scores(target, X)["variance_ratios"] for X in sets], axis=0)
    errors = np.mean([direction_scores(target, X)["mean_errors"] for X in sets], axis=0)
    return ratios, errors


@pytest.mark.parametrize("condition", [1e2, 1e4])
def test_every_eigen_direction_of_a_gaussian_on_linear_equalities(condition):
    # x^T A x / 2 on five linear equalities, d = 20 (15 directions on the set), n = 200, two
    # seeds pooled (400 particles). Each direction's variance ratio has a standard error of
    # sqrt(2 / 400) = 0.071 and its mean error 1 / sqrt(400) = 0.05 standard deviations for
    # exact draws (the largest of 15 is about 2.5 of those); the default must stay within 4.
    # Exact draws pass the same test (checked below), and the moves in isotropic coordinates
    # left the stiffest direction 4x too wide (46x without the moves).
    target = make_exact_target("linear_gaussian", num_vars=20, condition=condition)
    prog, x = target.build()
    sets = []
    for seed in (0, 1):
        result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=200,
                                                            alpha=target.alpha, seed=seed))
        assert result.feasible.all()
        sets.append(result.GetParticles(x))
    for X in (sets, [target.sample(200, np.random.default_rng(s)) for s in (10, 11)]):
        ratios, errors = _pooled(target, X)
        assert np.all(np.abs(ratios - 1.0) < 4 * np.sqrt(2.0 / 400)), ratios
        assert np.all(np.abs(errors) < 4 * np.sqrt(1.0 / 400)), errors
