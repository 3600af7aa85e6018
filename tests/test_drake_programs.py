"""The Drake program suite, the multi-start helper and the bench that compares them."""
import math
import os
import sys

import numpy as np
import pytest

from drake_svgd import multistart
from drake_svgd.multistart import count_distinct, program_feasible, solve_from_starts
from drake_svgd.problems import drake_programs
from drake_svgd.problems.drake_programs import BUILDERS, HS71_OPTIMUM

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "bench"))

import bench_drake_programs  # noqa: E402

needs_snopt = pytest.mark.skipif(not multistart.available("snopt"), reason="SNOPT not built")

#: Variables of each program (the pendulum: 20 steps + 42 states + 21 inputs; the cart-pole:
#: 30 steps + 124 states + 31 inputs; the acrobot: 2 x 10 control points + duration; the
#: point: 2 x 8 + duration).
NUM_VARS = {"ik_shelf": 7, "ik_shelf_point": 7, "pendulum_swingup": 83,
            "cartpole_swingup": 185, "acrobot_obstacle": 21, "point_disc": 17, "norms_l1_linf": 3,
            "norm_l2_lorentz": 3, "hs71": 4, "circle_linear": 2, "plane_quadratic": 3}


@pytest.fixture(scope="module")
def programs():
    return drake_programs.build_all()


def test_suite_names_every_builder():
    assert list(BUILDERS) == list(NUM_VARS)


@pytest.mark.parametrize("name", list(NUM_VARS))
def test_builder_builds_and_draws_seeded_starts(programs, name):
    p = programs[name]
    assert p.name == name and p.num_vars == NUM_VARS[name] == p.variables.size
    a = p.draw_starts(4, np.random.default_rng(3))
    b = p.draw_starts(4, np.random.default_rng(3))
    assert a.shape == (4, p.num_vars) and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, p.draw_starts(4, np.random.default_rng(4)))
    assert p.distinct_tolerance > 0 and p.alpha > 0


def test_unknown_program_name_raises():
    with pytest.raises(ValueError, match="unknown program 'nope'"):
        drake_programs.build("nope")


#: How many of the first starts SNOPT must turn into feasible answers (of 6): every program
#: gave at least 5 of 10 in development; 1 of 6 is the claim (SNOPT solves it at all), with
#: room for the harder IK and acrobot starts.
_FIRST_STARTS = 6


#: SNOPT takes 1-2 s per start on the cart-pole (its dynamics through MultibodyPlant's
#: AutoDiff): with --full only.
_SLOW_FOR_SNOPT = ("cartpole_swingup",)


@needs_snopt
@pytest.mark.parametrize("name", [pytest.param(name, marks=pytest.mark.slow)
                                  if name in _SLOW_FOR_SNOPT else name for name in NUM_VARS])
def test_snopt_finds_feasible_answers_and_check_satisfied_agrees(programs, name, full_size):
    if name in _SLOW_FOR_SNOPT and not full_size:
        pytest.skip("SNOPT on the cart-pole takes 1-2 s per start: --full")
    p = programs[name]
    starts = p.draw_starts(_FIRST_STARTS, np.random.default_rng(0))
    res = solve_from_starts(p.prog, starts, "snopt")
    assert res.solutions.shape == starts.shape and res.feasible.sum() >= 1
    constraints = p.prog.GetAllConstraints()
    by_hand = [p.prog.CheckSatisfied(constraints, x, 1e-6) for x in res.solutions]
    np.testing.assert_array_equal(res.feasible, by_hand)
    # costs: the sum of every cost binding at the answer
    x = res.solutions[0]
    assert res.costs[0] == pytest.approx(sum(float(np.sum(p.prog.EvalBinding(c, x)))
                                             for c in p.prog.GetAllCosts()))


@needs_snopt
def test_snopt_reaches_the_known_optima(programs):
    hs = programs["hs71"]
    res = solve_from_starts(hs.prog, hs.draw_starts(6, np.random.default_rng(0)), "snopt")
    # HS71's published optimum to its 8 digits (SNOPT's default tolerances give ~1e-7).
    assert np.min(res.costs[res.feasible]) == pytest.approx(HS71_OPTIMUM, abs=1e-5)
    circle = programs["circle_linear"]
    res = solve_from_starts(circle.prog, circle.draw_starts(4, np.random.default_rng(0)))
    np.testing.assert_allclose(res.solutions[res.feasible], [[-1.0, 0.0]] * res.feasible.sum(),
                               atol=1e-6)


@needs_snopt
def test_feasible_mask_marks_a_pushed_off_answer_infeasible(programs):
    # On the circle x1² + x2² = 1, scaling an answer by 1.01 violates the equality by
    # 0.0201 >> 1e-6: the mask must say so (and keep the true answer feasible).
    p = programs["circle_linear"]
    res = solve_from_starts(p.prog, p.draw_starts(3, np.random.default_rng(0)), "snopt")
    assert res.feasible.all()
    assert not program_feasible(p.prog, 1.01 * res.solutions).any()
    np.testing.assert_array_equal(program_feasible(p.prog, [[0.6, 0.8], [np.nan, 1.0]]),
                                  [True, False])


def test_feasible_mask_includes_the_bounding_box(programs):
    # Both points are on the plane x1 + x2 + x3 = 1; only the first is in the box [-3, 3]³.
    p = programs["plane_quadratic"]
    np.testing.assert_array_equal(program_feasible(p.prog, [[1.0, 1.0, -1.0],
                                                            [4.0, -1.5, -1.5]]), [True, False])


@needs_snopt
def test_parallel_solve_gives_the_serial_answers(programs):
    p = programs["hs71"]
    starts = p.draw_starts(4, np.random.default_rng(1))
    serial = solve_from_starts(p.prog, starts, "snopt")
    parallel = solve_from_starts(p.prog, starts, "snopt", parallel=True, num_threads=2)
    np.testing.assert_allclose(parallel.solutions, serial.solutions, atol=1e-9)
    np.testing.assert_array_equal(parallel.feasible, serial.feasible)


def test_unknown_solver_and_bad_starts_raise(programs):
    p = programs["circle_linear"]
    with pytest.raises(ValueError, match=r"`solver` must be one of \['ipopt', 'snopt'\], "
                                         r"got 'gurobi'"):
        solve_from_starts(p.prog, np.zeros((2, 2)), "gurobi")
    with pytest.raises(ValueError, match=r"`solver` must be one of"):
        multistart.available("nlopt")
    if multistart.available("snopt"):
        with pytest.raises(ValueError, match=r"`starts` must have shape \(N, 2\)"):
            solve_from_starts(p.prog, np.zeros((2, 3)), "snopt")


def test_count_distinct_on_a_hand_made_set():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 5.0]])
    # 3 clusters of 10 points each within 0.01 (max norm) of their centre, centres >= 1
    # apart: at tol 0.1 each cluster is one answer, whatever the order.
    X = np.repeat(centres, 10, axis=0) + rng.uniform(-0.01, 0.01, size=(30, 2))
    assert count_distinct(X, 0.1) == 3
    assert count_distinct(X[rng.permutation(30)], 0.1) == 3
    assert count_distinct(X, 2.0) == 2          # (0, 0) and (1, 0) merge; (0, 5) stays
    assert count_distinct(X, 1e-9) == 30        # every point on its own
    # scale: dividing x2 by 10 brings (0, 5) within 0.6 of (0, 0) in the scaled max norm
    assert count_distinct(X, 0.6, scale=[10.0, 10.0]) == 1
    assert count_distinct(np.empty((0, 2)), 0.1) == 0
    with pytest.raises(ValueError, match="`tol` must be positive"):
        count_distinct(X, 0.0)


def test_plane_quadratic_std_formula():
    # exp(-alpha |x|²) restricted to a plane: variance 1/(2 alpha) per in-plane direction.
    assert drake_programs.plane_quadratic_in_plane_std(4.0) == pytest.approx(
        1.0 / math.sqrt(8.0))


def test_bench_parses_options():
    assert bench_drake_programs.parse_options(["max_steps=50", "method=Q",
                                               "verbose=True"]) == {
        "max_steps": 50, "method": "Q", "verbose": True}
    parsed = bench_drake_programs.parse_options(["finish=(Restore(), Reseed())"])
    assert [p.name for p in parsed["finish"]] == ["restore", "reseed"]
    with pytest.raises(ValueError, match="`--option no_such`: not an SvgdOptions field"):
        bench_drake_programs.parse_options(["no_such=1"])
    with pytest.raises(ValueError, match="`--option` expects key=value"):
        bench_drake_programs.parse_options(["max_steps"])
    with pytest.raises(ValueError, match="`--option alpha` is set by the bench"):
        bench_drake_programs.parse_options(["alpha=2"])


@needs_snopt
def test_bench_table_runs_on_a_tiny_program():
    rows = bench_drake_programs.run(["plane_quadratic"], [3], extra={"max_steps": 5},
                                    skip_default=True, solvers=("snopt",), log=lambda _: None)
    assert [r["solver"] for r in rows] == ["SNOPT", "SVGD max_steps=5"]
    snopt, svgd = rows
    # SNOPT: the one minimiser (1/3, 1/3, 1/3), cost 1/3, from all 3 starts
    assert snopt["feasible"] == 3 and snopt["distinct"] == 1
    assert snopt["mean_cost"] == pytest.approx(1.0 / 3.0, abs=1e-6)
    assert svgd["n"] == 3 and svgd["status"].endswith(", 5 steps")
    assert 0 <= svgd["feasible"] <= 3 and svgd["seconds"] > 0
    text = bench_drake_programs.table(rows)
    assert text.count("\n") == 3 and "| plane_quadratic | 3 | SNOPT | 3 | 3 | 1 |" in text


def test_bench_reports_an_svgd_exception_as_its_status():
    # An option value that SvgdOptions rejects: the row carries the error, the run goes on.
    rows = bench_drake_programs.run(["circle_linear"], [2], extra={"method": "no_such"},
                                    skip_default=True, solvers=(), log=lambda _: None)
    assert len(rows) == 1 and rows[0]["feasible"] is None
    assert rows[0]["status"].startswith("ValueError: `method` must be one of")


@needs_snopt
def test_bench_gives_a_trajectory_row_its_phase_split_and_ratios():
    # point_disc is a KinematicTrajectoryOptimization: its SVGD row carries the phase split
    # (the phases' times add up to the instrumented run's wall, the SVGD loop made
    # evaluations), the SNOPT row the count of SNOPT's function evaluations, and the ratio
    # table SVGD's wall over SNOPT's from the same run.
    rows = bench_drake_programs.run(["point_disc"], [3], solvers=("snopt",),
                                    log=lambda _: None)
    snopt, svgd = rows
    assert snopt["function_evaluations"] >= 3          # at least one per start
    split = svgd["split"]
    total = sum(sum(kinds.values()) for kinds in split["seconds"].values())
    assert total == pytest.approx(split["wall"], rel=1e-9)
    assert split["evaluations"]["svgd"]["with_gradients"] >= svgd["steps"]
    (ratio,) = bench_drake_programs.ratio_rows(rows)
    assert ratio["over_snopt"] == pytest.approx(svgd["seconds"] / snopt["seconds"])
    assert ratio["ipopt_seconds"] is None and ratio["converged"] == svgd["converged"]
    table = bench_drake_programs.ratio_table(rows)
    assert "| point_disc | draw | 3 |" in table
    assert "point_disc phase" in bench_drake_programs.split_tables(rows)


def test_guess_starts_are_drawn_around_the_programs_initial_guess(programs):
    # The acrobot's initial guess: control points 0, duration 2 (its constructor's); the
    # guess starts are N(guess, 1) reflected into the box: centred there, inside the box.
    p = programs["acrobot_obstacle"]
    X = bench_drake_programs.draw_starts(p, 400, "guess")
    from drake_svgd.program import ProgramAdapter
    adapter = ProgramAdapter(p.prog)
    assert np.all((X >= adapter.lower) & (X <= adapter.upper))
    guess = np.nan_to_num(adapter.initial_guess)
    # 400 draws of std 1 (folded near the duration's bound 0.5): means within 0.2.
    np.testing.assert_allclose(X[:, :-1].mean(axis=0), guess[:-1], atol=0.2)
    assert abs(X[:, -1].mean() - 2.0) < 0.2
    with pytest.raises(ValueError, match="`kind` must be 'draw' or 'guess'"):
        bench_drake_programs.draw_starts(p, 2, "other")
