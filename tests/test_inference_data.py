"""SvgdResult.to_inference_data: ArviZ InferenceData under the program's variable names, the
Metropolis finish's chains as chains (drake_svgd.inference_data, stein.exact's report)."""
import math
import sys

import numpy as np
import pytest
from pydrake.solvers import MathematicalProgram

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.inference_data import metropolis_chains, variable_groups
from drake_svgd.result import SvgdResult, SvgdStatus
from drake_svgd.stein.exact import MAX_RECORDED_DRAWS, MetropolisMoves
from drake_svgd.stein.finish import Restore

arviz = pytest.importorskip("arviz")

N = 20
ALPHA = 5.0


def small_program():
    """Gaussian exp(-alpha |z|^2) on the plane x0 + x1 + y0 = 1, with a 2x2 matrix M of
    free Gaussian variables, everything boxed in [-2, 2]: three variable arrays of three
    shapes."""
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    y = prog.NewContinuousVariables(1, "y")
    M = prog.NewContinuousVariables(2, 2, "M")
    z = prog.decision_variables()
    prog.AddQuadraticCost(2.0 * np.eye(len(z)), np.zeros(len(z)), z)  # |z|^2
    prog.AddLinearConstraint(x[0] + x[1] + y[0] == 1)
    prog.AddBoundingBoxConstraint(-2, 2, z)
    return prog, x, y, M


@pytest.fixture(scope="module")
def solved():
    """The default Solve (its finish: 50 Metropolis moves, 25 after the burn-in)."""
    prog, x, y, M = small_program()
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=N, alpha=ALPHA, seed=0))
    return result, x, y, M


# --- names ------------------------------------------------------------------------------
def test_pydrake_element_names_group_into_arrays_in_order():
    groups = variable_groups(["x(0)", "x(1)", "t", "M(1,0)", "M(0,0)", "M(0,1)", "M(1,1)"])
    assert [(g.name, g.shape) for g in groups] == [("x", (2,)), ("t", ()), ("M", (2, 2))]
    # C order of the (2, 2) array: columns of M(0,0), M(0,1), M(1,0), M(1,1).
    np.testing.assert_array_equal(groups[2].columns, [4, 5, 3, 6])


def test_repeated_and_incomplete_names_are_made_unique():
    groups = variable_groups(["x(0)", "x(1)", "x(0)", "x(1)", "z(0)", "z(2)", "q", "q(0)"])
    assert [(g.name, g.shape) for g in groups] == [
        ("x", (2,)), ("x_1", (2,)), ("z(0)", ()), ("z(2)", ()), ("q", ()), ("q_1", (1,))]
    np.testing.assert_array_equal(groups[1].columns, [2, 3])


# --- a default Solve --------------------------------------------------------------------
def test_draws_are_the_metropolis_chains_under_the_variable_names(solved):
    result, x, y, M = solved
    idata = result.to_inference_data()
    posterior = idata.posterior
    assert list(posterior.data_vars) == ["x", "y", "M"]
    draws = 50 - 25  # the default's MetropolisMoves(num_moves=50), burn-in num_moves // 2
    assert posterior["x"].shape == (N, draws, 2)
    assert posterior["y"].shape == (N, draws, 1)
    assert posterior["M"].shape == (N, draws, 2, 2)
    assert posterior.attrs["draws"] == "metropolis_chains"
    assert posterior.attrs["inference_library"] == "drake_svgd"
    # Each chain ends at its particle, element by element (M's (i, j) is M[i, j]).
    np.testing.assert_array_equal(posterior["M"].values[:, -1], result.GetParticles(M))
    np.testing.assert_array_equal(posterior["x"].values[:, -1], result.GetParticles(x))
    # A chain: consecutive draws differ where a move was accepted (the finish reports an
    # acceptance rate of about 0.7 here; 0.3 leaves room for seeds).
    changed = np.any(np.diff(posterior["x"].values, axis=1) != 0, axis=-1)
    assert changed.mean() > 0.3


def test_cost_and_violation_of_every_draw_are_sample_stats(solved):
    result, *_ = solved
    stats = result.to_inference_data().sample_stats
    assert stats["cost"].shape == (N, 25)
    np.testing.assert_allclose(stats["cost"].values[:, -1], result.costs, rtol=1e-12)
    np.testing.assert_allclose(stats["lp"].values, -ALPHA * stats["cost"].values)
    # The moves never leave the feasible set.
    assert float(stats["violation"].max()) <= result.tolerance
    # The cost is |z|^2 of the draw itself.
    x = result.to_inference_data().posterior
    z2 = ((x["x"] ** 2).sum("x_dim_0") + (x["y"] ** 2).sum("y_dim_0")
          + (x["M"] ** 2).sum(["M_dim_0", "M_dim_1"]))
    np.testing.assert_allclose(stats["cost"].values, z2.values, rtol=1e-9, atol=1e-12)


def test_arviz_summary_reports_effective_sizes_of_the_chains(solved):
    result, *_ = solved
    summary = arviz.summary(result.to_inference_data())
    assert list(summary.index) == ["x[0]", "x[1]", "y[0]", "M[0, 0]", "M[0, 1]", "M[1, 0]",
                                   "M[1, 1]"]
    for column in ("ess_bulk", "ess_tail", "r_hat"):
        assert column in summary.columns and np.all(np.isfinite(summary[column]))
    # 20 chains of 25 draws of a well-mixing chain (acceptance ~0.7): an effective size of
    # about 200-300 for each coordinate; the 20 final particles alone count at most ~20.
    assert summary["ess_bulk"].min() > N


# --- without chains ---------------------------------------------------------------------
def test_without_metropolis_moves_the_particles_are_one_chain():
    prog, x, *_ = small_program()
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=N, alpha=ALPHA, seed=0,
                                                        method="Q", max_steps=200))
    assert metropolis_chains(result) is None
    idata = result.to_inference_data()
    assert idata.posterior.attrs["draws"] == "particles"
    assert idata.posterior["x"].shape == (1, N, 2)
    np.testing.assert_array_equal(idata.posterior["x"].values[0], result.GetParticles(x))
    np.testing.assert_array_equal(idata.sample_stats["cost"].values[0], result.costs)
    np.testing.assert_array_equal(idata.sample_stats["violation"].values[0],
                                  result.violations)


def test_a_result_without_decision_variables_names_its_columns_x():
    X = np.arange(6.0).reshape(3, 2)
    result = SvgdResult(particles=X, costs=np.zeros(3), violations=np.zeros(3),
                        tolerance=1e-6, num_gradient_steps=0, num_outer_iterations=0,
                        status=SvgdStatus.FEASIBLE_NOT_CONVERGED, history=[],
                        wall_time=0.0, options=None)
    posterior = result.to_inference_data().posterior
    assert list(posterior.data_vars) == ["x"]
    np.testing.assert_array_equal(posterior["x"].values[0], X)


def test_long_chains_are_thinned_to_at_most_the_recorded_draws():
    prog, x, *_ = small_program()
    # 410 moves, 200 of burn-in: 210 fixed-step moves, recorded every ceil(210 / 100) = 3
    # moves: 70 draws.
    finish = (Restore(), MetropolisMoves(num_moves=410, burn_in=200))
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=8, alpha=ALPHA, seed=0,
                                                        finish=finish))
    every = math.ceil(210 / MAX_RECORDED_DRAWS)
    assert metropolis_chains(result).shape == (8, math.ceil(210 / every), 7)
    assert result.to_inference_data().posterior["x"].shape == (8, 70, 2)


# --- errors -------------------------------------------------------------------------------
def test_without_arviz_the_error_names_the_extra(solved, monkeypatch):
    result, *_ = solved
    monkeypatch.setitem(sys.modules, "arviz", None)  # `import arviz` now raises ImportError
    with pytest.raises(ImportError, match=r"drake_svgd\[diagnostics\]"):
        result.to_inference_data()


# --- results kept -------------------------------------------------------------------------
def test_a_saved_and_loaded_result_keeps_its_chains_as_arrays(solved, tmp_path):
    result, *_ = solved
    path = tmp_path / "result.npz"
    result.save(path)
    with np.load(path, allow_pickle=False) as data:
        saved = [k for k in data.files if k.startswith("finish_chains_")]
        assert len(saved) == 1 and data[saved[0]].shape == (N, 25, 7)
        assert "\"chains\"" not in str(data["meta"])  # not also written into the JSON
    loaded = type(result).load(path)
    idata, original = loaded.to_inference_data(), result.to_inference_data()
    assert list(idata.posterior.data_vars) == ["x", "y", "M"]  # found by name after load
    for name in ("x", "y", "M"):
        np.testing.assert_array_equal(idata.posterior[name], original.posterior[name])
    # The loaded result has no program to evaluate the draws with: no sample statistics.
    assert "sample_stats" not in idata.groups()
    assert np.all(np.isfinite(arviz.summary(idata)["ess_bulk"]))


def test_an_unpickled_copy_gives_the_same_inference_data(solved):
    import pickle
    result, *_ = solved
    copy = pickle.loads(pickle.dumps(result))
    np.testing.assert_array_equal(copy.to_inference_data().posterior["M"],
                                  result.to_inference_data().posterior["M"])
