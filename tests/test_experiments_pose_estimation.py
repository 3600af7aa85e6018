"""The Stein ICP experiment (paper Sec. V-C): its step rule and statistics on hand-made data,
and a real run (rendered scene, SE(3) kernel, fresh subset per step) at a quick size;
``pytest --full`` runs the paper's 300 particles."""
import json

import numpy as np
import pytest

from drake_svgd.experiments.pose_estimation import (
    CASES_BY_NAME,
    PAPER_CLAIMS,
    TimedKDTree,
    TimedKernel,
    format_table,
    run_pose_estimation,
)
from drake_svgd.multistart import program_feasible
from drake_svgd.problems.pose_estimation import make_pose_problem
from drake_svgd.stein.se3_kernel import SE3Kernel


# ----------------------------------------------------------------------------- timing
def test_timing_wrappers_count_what_they_wrap():
    rng = np.random.default_rng(3)
    tree = TimedKDTree(rng.normal(size=(500, 3)))
    d, _ = tree.query(rng.normal(size=(40, 3)), k=1)
    assert tree.calls == 1 and tree.points == 40 and tree.seconds > 0 and d.shape == (40,)
    kernel = TimedKernel(SE3Kernel())
    X = np.hstack([rng.normal(size=(5, 3)), 0.3 * rng.normal(size=(5, 3))])
    out = kernel(X)
    np.testing.assert_array_equal(out.matrix, SE3Kernel()(X).matrix)
    assert kernel.calls == 1 and kernel.seconds > 0


# ----------------------------------------------------------------------------- the run
def _check_run(report, n, tmp_path):
    rows = {r.case: r for r in report.rows}
    qp, free = rows["constrained_qp"], rows["unconstrained_icp"]
    table = format_table(report)
    # Every constrained particle ends exactly upright, on the table and above it: the run's
    # finish projection is exact (the tilt components are set to 0), whatever SVGD left,
    # and the result's own verdict says so (its violations are of the returned particles).
    assert qp.tilt_exact_fraction == 1.0 and qp.max_tilt_component == 0.0, table
    assert qp.below_table_fraction == 0.0 and qp.off_table_fraction == 0.0, table
    assert qp.feasible_fraction == 1.0 and qp.max_violation <= 1e-6, table
    assert qp.status != "infeasible_particles", table
    # Drake's own CheckSatisfied agrees on the particles the report keeps.
    constraints = make_pose_problem(report.scene_cloud, np.zeros((1, 3)), subset_size=1,
                                    rng=np.random.default_rng(0))
    assert program_feasible(constraints.prog, report.particles["constrained_qp"], 1e-6).all()
    # ... and the projection only finishes the job: most of SVGD's own particles are
    # upright to 1e-6 already (measured: 80 % at 20 particles and 240 steps, where a few
    # that started nearly upside down are still turning; 100 % at 300 and 500).
    assert qp.restoration_max_rotation == pytest.approx(qp.svgd_max_tilt_angle, rel=1e-6)
    assert qp.svgd_tilt_exact_fraction >= 0.5, table
    # From the table-wide start, with the capture stage, the mode is near the truth
    # (measured: 8-11 mm at 30-300 particles; the unseen back and the 6 mm shorter model
    # bias it towards the camera and up); 2.5 cm is far inside the table's 0.4 m.
    assert qp.mode_position_error_norm < 0.025, table
    assert qp.median_position_error < 0.03, table
    # Without the constraints nothing keeps the can upright: its tilt is not at 1e-6.
    assert free.max_tilt_angle > 1e-4
    # Timing split adds up and names the nearest-neighbour work (n * subset model points
    # per evaluation, at least one evaluation per step).
    for r in report.rows:
        assert r.nn_points_per_step >= n * report.subset_size
        total = r.nn_seconds_per_step + r.kernel_seconds_per_step + r.rest_seconds_per_step
        assert total == pytest.approx(r.seconds_per_step, rel=1e-9)
    saved = json.loads((tmp_path / "pose_estimation.json").read_text())
    assert [r["case"] for r in saved["rows"]] == ["constrained_qp", "unconstrained_icp"]
    assert np.asarray(saved["particles"]["constrained_qp"]).shape == (n, 6)
    for name in ("pose_estimation_constrained_qp", "pose_estimation_unconstrained_icp",
                 "scene_cloud", "pose_estimation_comparison"):
        assert (tmp_path / f"{name}.png").stat().st_size > 20_000
    assert "| constrained_qp (quadratic_penalty) | broad, table | " in table
    assert PAPER_CLAIMS["z"] in table


@pytest.mark.slow
def test_constrained_icp_from_the_table_wide_start(tmp_path, full_size):
    # 240 steps (48 of them on the capture cost) at 20 particles (~10 s on a quiet machine);
    # --full runs the paper's 300 particles.
    n, steps = (300, 500) if full_size else (20, 240)
    cases = [CASES_BY_NAME["constrained_qp"], CASES_BY_NAME["unconstrained_icp"]]
    report = run_pose_estimation(num_particles=n, max_steps=steps, cases=cases,
                                 out_dir=str(tmp_path), log=None)
    _check_run(report, n, tmp_path)
