"""The 2D experiment: every paper cell is reported, and the default method is accurate and
exactly feasible. Quick size by default; ``pytest --full`` runs the paper's 2000 particles."""
import io
import json

import numpy as np
import pytest

from drake_svgd.experiments.toy_2d import (
    DEFAULT_CELLS,
    PAPER_EMD,
    ProgressLines,
    cell_options,
    expected_cost,
    format_table,
    run_toy_2d,
)
from drake_svgd.problems.toy_2d import log_density, make_toy_2d_problem, rejection_sample
from drake_svgd.stein.stopping import DisplacementTest, StationarityTest


def test_rejection_sampler_matches_the_exact_marginal_mean():
    # E[x1] under exp(-(x1+x2)) on the disk, by quadrature on a fine grid (independent of the
    # sampler). With 20000 samples the standard error of the mean is about 0.6/sqrt(2e4)
    # = 0.004; 0.02 is five standard errors.
    grid = np.linspace(-np.sqrt(2), np.sqrt(2), 1201)
    G1, G2 = np.meshgrid(grid, grid)
    w = np.exp(log_density(np.stack([G1, G2], axis=-1)))
    exact_mean = float((w * G1).sum() / w.sum())
    X = rejection_sample(20_000, np.random.default_rng(0))
    assert np.all(np.sum(X * X, axis=1) <= 2.0)
    assert abs(X[:, 0].mean() - exact_mean) < 0.02
    assert abs(X[:, 1].mean() - exact_mean) < 0.02


def test_toy_program_is_what_a_drake_user_writes():
    toy = make_toy_2d_problem()
    kinds = sorted(type(b.evaluator()).__name__ for b in toy.prog.GetAllConstraints())
    assert kinds == ["BoundingBoxConstraint", "QuadraticConstraint"]


def test_table_reports_every_paper_cell(tmp_path):
    # Tiny run: the shape of the report, not its accuracy (that is the next test).
    report = run_toy_2d(num_particles=40, max_steps=40, out_dir=str(tmp_path), log=None)
    cells = {(r.method, r.formulation) for r in report.rows}
    assert set(PAPER_EMD) <= cells and set(DEFAULT_CELLS) == cells
    table = format_table(report)
    for (method, formulation), paper in PAPER_EMD.items():
        assert f"| {method} | {formulation} |" in table and f"{paper:.3f}" in table
    saved = json.loads((tmp_path / "toy_2d.json").read_text())
    assert len(saved["rows"]) == len(DEFAULT_CELLS)
    assert (tmp_path / "toy_2d.png").stat().st_size > 10_000
    for row in report.rows:  # every row's numbers are the run's, not placeholders
        assert np.isfinite(row.emd) and 0 <= row.feasible_fraction <= 1
        assert 1 <= row.gradient_steps <= 40


def test_cells_in_worker_processes_give_the_serial_numbers():
    # Each worker builds its own program and pins BLAS to one thread, as the serial run
    # does, so the pool may change the order cells finish in but not one bit of their
    # particles or scores. One cell per method, small enough to run in seconds.
    cells = (("Q", "augmented_lagrangian"), ("p", "quadratic_penalty"),
             ("hybrid", "augmented_lagrangian"))
    runs, logs = {}, {}
    for workers in (1, 2):
        logs[workers] = []
        runs[workers] = run_toy_2d(num_particles=40, max_steps=40, cells=cells, out_dir=None,
                                   workers=workers, log=logs[workers].append)
    serial, pooled = runs[1], runs[2]
    assert pooled.noise_floor == serial.noise_floor
    for a, b in zip(serial.rows, pooled.rows):
        assert (a.method, a.formulation) == (b.method, b.formulation)  # the order asked for
        assert (a.emd, a.gradient_steps, a.max_violation) == (b.emd, b.gradient_steps,
                                                              b.max_violation)
        key = f"{a.method}/{a.formulation}"
        assert len(serial.snapshots[key]) == len(pooled.snapshots[key])
        for x, y in zip(serial.snapshots[key], pooled.snapshots[key]):
            np.testing.assert_array_equal(x, y)
    for lines in logs.values():  # a line per cell as it finishes, the total, the schedule
        assert len(lines) == len(cells) + 2
        for (method, formulation) in cells:
            assert sum(f" {method} " in line and formulation in line and "EMD" in line
                       and "steps" in line for line in lines) == 1
        assert "3 cells in" in lines[-2] and lines[-1].startswith("  worker 0: ")
    assert logs[2][-1].count("worker ") == 2 and logs[1][-1].count("worker ") == 1
    # The schedule names every cell once, each on a worker, in a window inside the run, and
    # two cells on one worker never overlap.
    for report, workers in ((serial, 1), (pooled, 2)):
        assert sorted(e["cell"] for e in report.schedule) == sorted(f"{m}/{f}" for m, f in cells)
        assert {e["worker"] for e in report.schedule} <= set(range(workers))
        for w in range(workers):
            mine = sorted((e["start"], e["end"]) for e in report.schedule if e["worker"] == w)
            # (times rounded to 10 ms)
            assert all(0 <= a <= b <= report.wall_time + 0.01 for a, b in mine)
            assert all(b <= c for (_, b), (c, _) in zip(mine, mine[1:]))
    assert all(r.cpu_time > 0 for r in pooled.rows)


def test_progress_lines_turn_a_bar_into_whole_lines():
    # A bar's redraws (after a carriage return) become lines after the cell's label: with
    # an interval no redraw reaches, only the first and the bar's last state (when it
    # closes with a newline); plain text passes through as it is.
    out = io.StringIO()
    stream = ProgressLines("p/log_barrier", out, interval=1e9)
    for k in range(5):
        stream.write(f"\rSVGD p: {k}/4   ")
    stream.write("\n")
    stream.write("a warning\n")
    assert out.getvalue().splitlines() == ["  p/log_barrier: SVGD p: 0/4",
                                           "  p/log_barrier: SVGD p: 4/4", "a warning"]
    every = io.StringIO()
    stream = ProgressLines("Q/log_barrier", every, interval=0.0)
    for k in range(3):
        stream.write(f"\rSVGD Q: {k}/2")
    assert every.getvalue().splitlines() == [f"  Q/log_barrier: SVGD Q: {k}/2" for k in range(3)]


def test_the_pool_starts_the_longest_cells_first():
    costs = [expected_cost(m, f) for m, f in DEFAULT_CELLS]
    longest = max(costs)
    assert {c for c, cost in zip(DEFAULT_CELLS, costs) if cost == longest} == {
        ("p", "augmented_lagrangian"), ("p", "relaxed_log_barrier"), ("p", "quadratic_penalty")}
    assert expected_cost("no_such_method", "log_barrier") == 1.0


def test_workers_must_be_positive():
    with pytest.raises(ValueError, match="`workers`"):
        run_toy_2d(num_particles=20, max_steps=5, out_dir=None, workers=0, log=None)


def test_q_cells_stop_on_stationarity_and_the_others_keep_their_recipe():
    assert isinstance(cell_options("Q", "log_barrier", 10, 1.0, 0, 10).stopping,
                      StationarityTest)
    for method in ("p", "hybrid"):
        assert cell_options(method, "augmented_lagrangian", 10, 1.0, 0, 10).stopping is None
    report = run_toy_2d(num_particles=30, max_steps=20, out_dir=None, make_figure=False,
                        cells=(("Q", "quadratic_penalty"), ("p", "quadratic_penalty")),
                        workers=1, log=None)
    tests = {r.method: r.inner_test for r in report.rows}
    assert tests == {"Q": "stationarity 0.001",
                     "p": f"displacement {DisplacementTest().tolerance:g}"}


@pytest.mark.slow
def test_hybrid_is_accurate_and_exactly_feasible_and_beats_q(tmp_path, full_size):
    n, steps = (2000, 2000) if full_size else (300, 1000)
    report = run_toy_2d(num_particles=n, max_steps=steps, out_dir=None, make_figure=False,
                        cells=(("hybrid", "augmented_lagrangian"), ("Q", "augmented_lagrangian")),
                        log=None)
    table = format_table(report)
    rows = {(r.method, r.formulation): r for r in report.rows}
    hybrid = rows[("hybrid", "augmented_lagrangian")]
    q_al = rows[("Q", "augmented_lagrangian")]
    # The claim of the default method: every particle feasible at 1e-6 ...
    assert hybrid.feasible_fraction == 1.0 and hybrid.max_violation <= 1e-6, table
    # ... and as close to the exact distribution as the sampling noise allows. The floor is the
    # mean EMD between independent exact sets of the same size; 1.2x is the target at
    # the full size (measured: 0.90x). At the quick size we allow 1.5x: the four-set average
    # of the floor itself moves by about 10 % at 300 samples (measured there: about 0.9x).
    limit = 1.2 if full_size else 1.5
    assert hybrid.emd_over_floor <= limit, table
    # The Q method piles particles on the boundary (measured 1.8x the floor at the quick
    # size, 3.3x at the full size): it must score clearly worse than the hybrid, from the
    # same initial particles.
    assert q_al.emd > 1.3 * hybrid.emd, table
