"""The benchmark suite's own arithmetic (no timing asserts: speed is reported, not tested)."""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "bench"))

import bench_scaling  # noqa: E402
import bench_stein_step  # noqa: E402


def test_fitted_exponent_recovers_a_power_law():
    # t = 3 n^2 exactly: log t = log 3 + 2 log n, slope 2 over n >= 1000; the n = 10 point
    # (t = 1, far off the law) must be left out of the fit.
    ns = [10, 1000, 2000, 5000]
    ts = [1.0] + [3.0 * n ** 2 for n in ns[1:]]
    assert bench_scaling.fitted_exponent(ns, ts) == pytest.approx(2.0, abs=1e-12)


def test_fused_limit_computes_k_times_b():
    # The limit loop must do the real work: exp of every pair once and K @ [G, X, 1].
    rng = np.random.default_rng(0)
    X, G = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    h = 1.3
    K = np.exp(-np.sum((X[:, None] - X[None]) ** 2, axis=-1) / h)
    B = np.hstack([G, X, np.ones((50, 1))])
    for run in (bench_stein_step.fused_limit(X, G, h, block=16),
                bench_stein_step.full_matrix_limit(X, G, h)):
        np.testing.assert_allclose(run(), K @ B, rtol=1e-12, atol=1e-12)


def test_scaling_rows_report_time_and_memory():
    out = bench_scaling.run(sizes=(10, 40), dims=(2,), eager_max_n=10)
    assert [(r["n"], r["d"]) for r in out["rows"]] == [(10, 2), (40, 2)]
    assert all(r["time_s"] > 0 and r["peak_bytes"] > 0 for r in out["rows"])
    assert "eager_time_s" in out["rows"][0] and "eager_time_s" not in out["rows"][1]
    assert out["rows"][1]["naive_tensor_bytes"] == 40 * 40 * 2 * 8


def test_suite_rejects_an_unknown_benchmark(capsys):
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    from bench.__main__ import main
    with pytest.raises(SystemExit):
        main(["--only", "no_such_bench"])
    assert "unknown benchmark(s) ['no_such_bench']" in capsys.readouterr().err


def test_binding_profile_counts_every_binding_of_a_drake_program():
    # The IK shelf program has one quadratic cost and three IK constraints (position,
    # orientation, clearance); every one is profiled once, on its own evaluation path.
    import bench_binding_profile

    from drake_svgd.problems.drake_programs import build

    result = bench_binding_profile.profile("ik_shelf", n=3, repeats=1)
    prog = build("ik_shelf").prog
    expected = len(prog.GetAllCosts()) + sum(
        1 for b in prog.GetAllConstraints()
        if type(b.evaluator()).__name__ != "BoundingBoxConstraint")
    assert sum(r["count"] for r in result["rows"]) == expected
    assert {r["path"] for r in result["rows"]} >= {"generic", "quadratic"}
    assert all(r["ms"] > 0 for r in result["rows"]) and result["step_ms"] > 0
    assert "| ik_shelf | 3 | constraint | MinimumDistanceLowerBoundConstraint | generic | 1 |" \
        in bench_binding_profile.markdown([result])


def test_solver_split_times_the_programs_evaluations_inside_the_phase():
    # The split of bench_overhead: the default's SVGD phase on the circle program; the time
    # in the program's evaluations is a part of the phase (a share in (0, 1)), and every step
    # evaluates at least once.
    import bench_overhead

    row = bench_overhead.solver_split("circle_linear", 20)
    assert row["steps"] > 0 and row["evaluations"] >= row["steps"]
    assert 0.0 < row["evaluation_share"] < 1.0
    assert row["evaluation_share"] + row["overhead_share"] == pytest.approx(1.0)
    assert row["step_ms"] == pytest.approx(1e3 * row["phase_s"] / row["steps"])
