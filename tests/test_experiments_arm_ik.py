"""The arm IK experiment (paper V-B): helpers with hand-derived answers, then the experiment
at a quick size (``pytest --full``: the paper's 10/50/100 particles and 50 SNOPT solves)."""
import json

import numpy as np
import pytest

from drake_svgd.experiments.arm_ik import (
    ABLATION,
    DESIGNS,
    PAPER_STEPS,
    format_ablation,
    format_snopt,
    format_spread,
    format_table,
    initial_particles,
    run_arm_ik,
    run_cell,
)
from drake_svgd.problems.arm_ik import make_arm_ik_problem
from drake_svgd.stein.methods import RECIPES, Recipe


@pytest.fixture(scope="module")
def arm():
    return make_arm_ik_problem()


def test_initial_particles_fill_the_central_fraction_of_each_joint_range(arm):
    X = initial_particles(arm, 2000, seed=0, box_fraction=0.5)
    mid = 0.5 * (arm.q_lower + arm.q_upper)
    quarter = 0.25 * (arm.q_upper - arm.q_lower)
    assert np.all(np.abs(X - mid) <= quarter)
    # Uniform on [mid - r/4, mid + r/4]: the max of 2000 draws is within r/4 * (1 - 1/200)
    # of the edge with probability 1 - (1 - 1/400)^2000 > 0.99.
    assert np.all(np.abs(X - mid).max(axis=0) > 0.99 * quarter)
    with pytest.raises(ValueError, match="`box_fraction` must be in"):
        initial_particles(arm, 3, seed=0, box_fraction=1.5)


def test_row_normalised_kernel_rescales_each_stein_direction_by_n_over_its_kernel_mass():
    # The kernel the arm's p method and the default use (``RBFKernel(normalization="row")``).
    from drake_svgd.stein.kernels import RBFKernel, stein_direction
    # Two particles 1 apart: median squared distance 1, h = 1 / log(3), so
    # k_12 = exp(-1 / h) = 1/3, each row's mass is 4/3 and n / mass = 2 / (4/3) = 1.5.
    X = np.array([[0.0, 0.0], [1.0, 0.0]])
    G = np.array([[0.3, -1.0], [2.0, 0.5]])
    e = RBFKernel(normalization="row")(X)
    np.testing.assert_allclose(np.asarray(e.matrix).sum(axis=1), [2.0, 2.0])
    np.testing.assert_allclose(stein_direction(e, G),
                               1.5 * stein_direction(RBFKernel()(X), G), rtol=1e-12)
    # A per-particle positive rescaling: where the plain direction vanishes, so does this one.
    plain = RBFKernel()(X)
    G0 = np.linalg.solve(np.asarray(plain.matrix), -plain.repulsion)  # K G0 + repulsion = 0
    assert np.abs(stein_direction(plain, G0)).max() < 1e-12
    assert np.abs(stein_direction(e, G0)).max() < 1e-12


@pytest.mark.slow
def test_experiment_reports_every_cell_and_every_particle_is_feasible(tmp_path, full_size):
    counts = (10, 50, 100) if full_size else (10,)
    steps = 1000 if full_size else 300
    report = run_arm_ik(particle_counts=counts, p_particle_counts=counts[:2],
                        ablation_particles=50 if full_size else None,
                        max_steps=steps, num_snopt=50 if full_size else 6,
                        reference_steps=600 if full_size else 20,
                        out_dir=str(tmp_path), meshcat=False, log=None)
    table = format_table(report)
    # Every row of the paper's setting that our counts cover is in the table, with its number.
    for (method, formulation, n), paper in PAPER_STEPS.items():
        if n in counts:
            assert f"| {method}/{formulation} (ours) | {n} |" in table
            assert (paper is None and "failed in 100,000" in table) or f"~{paper:,}" in table
    saved = json.loads((tmp_path / "arm_ik.json").read_text())
    assert len(saved["rows"]) == len(report.rows) == 3 * len(counts) + len(counts[:2])
    assert (tmp_path / "arm_ik.png").stat().st_size > 10_000
    rows = {(r.method, r.formulation, r.num_particles): r for r in report.rows}
    # The distribution, not only feasibility: the reference sampler ran, and every Q row is
    # compared with it (the numbers themselves are the experiment's output, not asserted).
    spread = format_spread(report.spread, report.alpha)
    assert "| reference (random walk) |" in spread and "| SNOPT solutions |" in spread
    assert all(r.ks_vs_reference is not None for r in report.rows)
    assert "reference" in np.load(tmp_path / "arm_ik_particles.npz").files
    # The requirement 4 for our Q design: every final particle feasible at 1e-6,
    # checked again here by Drake's own CheckSatisfied, the joint limits and the clearance.
    arm = make_arm_ik_problem()
    for n in counts:
        q_al = rows[("Q", "augmented_lagrangian", n)]
        assert q_al.steps_to_feasible is not None, table
        Q = report.particles[f"Q/augmented_lagrangian/{n}"]
        cons = arm.prog.GetAllConstraints()
        assert all(arm.prog.CheckSatisfied(cons, q, 1e-6) for q in Q)
        assert np.all((Q >= arm.q_lower) & (Q <= arm.q_upper))
        assert arm.check_particles(Q)["min_clearance"].min() >= arm.clearance_margin - 1e-6
        assert q_al.check_satisfied_fraction == 1.0 and q_al.within_limits_fraction == 1.0
    if full_size:
        # The target: Q at 50 particles feasible within 1000 steps; the p method at
        # 10 and 50 particles converges too (every particle feasible, re-checked by Drake).
        assert rows[("Q", "augmented_lagrangian", 50)].steps_to_feasible <= 1000
        for n in (10, 50):
            p_al = rows[("p", "augmented_lagrangian", n)]
            assert p_al.steps_to_feasible is not None and p_al.restored == 0, table
            assert p_al.check_satisfied_fraction == 1.0 and p_al.within_limits_fraction == 1.0
            Q = report.particles[f"p/augmented_lagrangian/{n}"]
            assert arm.check_particles(Q)["clear"].all()
        assert len(report.ablation) == len(ABLATION)
        assert format_ablation(report).count("\n| ") == len(ABLATION) + 1
    snopt = report.snopt
    if snopt is not None:
        assert snopt.num_checked <= snopt.num_success <= snopt.num_solves
        assert 1 <= snopt.num_distinct <= snopt.num_checked
        assert f"| {snopt.num_solves} | {snopt.num_success} |" in format_snopt(snopt)


def test_restoration_after_a_short_run_makes_every_particle_feasible(arm):
    """Five steps leave every particle far from the manifold; the design's Gauss-Newton
    restoration (the ``"manifold"`` preset's ``finish=(Restore(),)``) then brings each onto
    the feasible set, checked by Drake's CheckSatisfied, the joint limits and the clearance."""
    fraction, recipe = DESIGNS["ours"]["Q"]
    assert recipe is RECIPES["manifold"]
    row, Q = run_cell(arm, "short", "Q", "augmented_lagrangian", 4, fraction, recipe,
                      10.0, 5, seed=1)
    assert row.gradient_steps == 5 and row.restored >= 1
    assert row.feasible_fraction == 1.0 and row.steps_to_feasible == 5
    assert row.status.endswith(f"after {row.restored} restored")
    check = arm.check_particles(Q)
    assert check["satisfied"].all() and check["within_limits"].all() and check["clear"].all()
    # Without the finish the same run stays infeasible.
    row, _ = run_cell(arm, "short", "Q", "augmented_lagrangian", 4, fraction,
                      recipe.replace(finish=()), 10.0, 5, seed=1)
    assert row.restored == 0 and row.feasible_fraction < 1.0


def test_design_tables_hold_recipes_and_keep_their_schedule_under_another_formulation(arm):
    """Every design and ablation row is a Recipe (no pseudo-options); the Q design keeps its
    schedule when run with the quadratic penalty."""
    recipes = [r for d in DESIGNS.values() for _, r in d.values()] + [a[-1] for a in ABLATION]
    assert all(isinstance(r, Recipe) for r in recipes)
    assert [a[-1] for a in ABLATION].count(RECIPES["manifold"]) == 1
    row, _ = run_cell(arm, "qp", "Q", "quadratic_penalty", 3, 0.5, "manifold", 10.0, 1,
                      seed=2)
    assert row.formulation == "quadratic_penalty" and row.gradient_steps == 1
    qp = RECIPES["manifold"].replace(formulation="quadratic_penalty").formulation
    assert (qp.name, qp.initial_penalty, qp.max_penalty) == ("quadratic_penalty", 10.0, 1e8)


def test_pairwise_pose_distances_of_a_pure_joint_7_rotation(arm):
    """Rotating only the last joint turns the flange about its own z axis: the pose distance
    between q and q + t e_7 is |t| (unit weights: ‖ξ‖ = |ω| = |t|, no translation)."""
    from drake_svgd.experiments.arm_ik import pairwise_pose_distances
    q = initial_particles(arm, 1, seed=2, box_fraction=0.5)[0]
    Q = np.stack([q, q + [0, 0, 0, 0, 0, 0, 0.3], q + [0, 0, 0, 0, 0, 0, -0.2]])
    np.testing.assert_allclose(pairwise_pose_distances(arm, Q), [0.3, 0.2, 0.5], atol=1e-9)
