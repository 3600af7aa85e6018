"""Tests for the iiwa14 model and the SE(3)-Gaussian arm IK problem (paper Sec. V-B).

Everything runs on a real MultibodyPlant + SceneGraph; nothing is mocked.
"""
from __future__ import annotations

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.math import RollPitchYaw, RotationMatrix
from pydrake.solvers import SnoptSolver

from drake_svgd.problems.arm_ik import (
    ARM_LINKS,
    EE_FRAME,
    TABLE_CENTER_X,
    TABLE_SIZE,
    fk_timing,
    make_arm_ik_problem,
)

# Published iiwa14 numbers, from RobotLocomotion/drake
# manipulation/models/iiwa_description/urdf/iiwa14_primitive_collision.urdf
# (joint <origin xyz rpy>, <limit lower upper velocity>); all axes are +z of the joint frame.
PUBLISHED = {
    # name: (xyz, rpy, lower, upper, velocity)
    "iiwa_joint_1": ((0, 0, 0.1575), (0, 0, 0), -2.96705972839, 2.96705972839, 1.4835298641951802),
    "iiwa_joint_2": ((0, 0, 0.2025), (np.pi / 2, 0, np.pi), -2.09439510239, 2.09439510239,
                     1.4835298641951802),
    "iiwa_joint_3": ((0, 0.2045, 0), (np.pi / 2, 0, np.pi), -2.96705972839, 2.96705972839,
                     1.7453292519943295),
    "iiwa_joint_4": ((0, 0, 0.2155), (np.pi / 2, 0, 0), -2.09439510239, 2.09439510239,
                     1.3089969389957472),
    "iiwa_joint_5": ((0, 0.1845, 0), (-np.pi / 2, np.pi, 0), -2.96705972839, 2.96705972839,
                     2.2689280275926285),
    "iiwa_joint_6": ((0, 0, 0.2155), (np.pi / 2, 0, 0), -2.09439510239, 2.09439510239,
                     2.356194490192345),
    "iiwa_joint_7": ((0, 0.081, 0), (-np.pi / 2, np.pi, 0), -3.05432619099, 3.05432619099,
                     2.356194490192345),
}
# Height of the EE at q = 0: the arm is straight up, so the sum of the joint offsets
# 0.1575 + 0.2025 + 0.2045 + 0.2155 + 0.1845 + 0.2155 + 0.081 plus the 0.045 flange.
EE_HEIGHT_AT_ZERO = 1.306


@pytest.fixture(scope="module")
def prob():
    return make_arm_ik_problem()


@pytest.fixture(scope="module")
def prob_sq():
    return make_arm_ik_problem(constraint_form="squared", vectorized=False)


def _fd(fn, Q, h=1e-6):
    v, J = fn(Q)
    n = Q.shape[0]
    v = np.asarray(v).reshape(n, -1)
    J = np.asarray(J).reshape(n, v.shape[1], Q.shape[1])
    Jn = np.zeros_like(J)
    for j in range(Q.shape[1]):
        E = np.zeros_like(Q)
        E[:, j] = h
        Jn[:, :, j] = (np.asarray(fn(Q + E)[0]).reshape(n, -1)
                       - np.asarray(fn(Q - E)[0]).reshape(n, -1)) / (2 * h)
    return J, Jn


def _assert_close(J, Jn, rtol=1e-5):
    scale = np.maximum(1.0, np.abs(Jn))
    err = np.abs(J - Jn) / scale
    assert err.max() < rtol, f"max scaled error {err.max():.3e}"


# ---------------------------------------------------------------------------- model
def test_model_joints_match_published(prob):
    plant = prob.plant
    assert plant.num_positions() == 7
    lower, upper = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    vel = plant.GetVelocityUpperLimits()
    for i, (name, (xyz, rpy, lo, up, v)) in enumerate(PUBLISHED.items()):
        joint = plant.GetJointByName(name)
        assert joint.position_start() == i
        assert lower[i] == pytest.approx(lo, abs=1e-12)
        assert upper[i] == pytest.approx(up, abs=1e-12)
        assert vel[i] == pytest.approx(v, abs=1e-12)
        assert -plant.GetVelocityLowerLimits()[i] == pytest.approx(v, abs=1e-12)
        np.testing.assert_allclose(joint.revolute_axis(), [0, 0, 1], atol=1e-12)
        X = joint.frame_on_parent().GetFixedPoseInBodyFrame()
        np.testing.assert_allclose(X.translation(), xyz, atol=1e-12)
        R_pub = RotationMatrix(RollPitchYaw(rpy)).matrix()
        np.testing.assert_allclose(X.rotation().matrix(), R_pub, atol=1e-12)
    # World-welded base.
    assert plant.GetBodyByName("iiwa_link_0").is_floating_base_body() is False


def test_fk_at_zero_matches_published_height(prob):
    X = prob.ee_pose(np.zeros(7))
    np.testing.assert_allclose(X.translation(), [0, 0, EE_HEIGHT_AT_ZERO], atol=1e-12)
    np.testing.assert_allclose(X.rotation().matrix(), np.eye(3), atol=1e-12)


# ---------------------------------------------------------------------------- derivatives
def test_batch_jacobians_vs_finite_differences(prob, prob_sq):
    Q = prob.random_q(6, seed=11)
    for fn in (prob.cost_batch, prob.tilt_batch, prob.height_batch, prob.clearance_batch,
               prob_sq.tilt_batch, prob_sq.height_batch):
        J, Jn = _fd(fn, Q)
        _assert_close(J, Jn)


def test_jacobians_vs_drake_autodiff(prob):
    """Tilt and height residuals recomputed on Drake's AutoDiffXd plant."""
    ad_plant = prob.plant.ToAutoDiffXd()
    ctx = ad_plant.CreateDefaultContext()
    ee, world = ad_plant.GetFrameByName(EE_FRAME), ad_plant.world_frame()
    R_WT = prob.X_WT.rotation().matrix()
    Q = prob.random_q(4, seed=5)
    ht, Jt = prob.tilt_batch(Q)
    hz, Jz = prob.height_batch(Q)
    for i, q in enumerate(Q):
        ad_plant.SetPositions(ctx, InitializeAutoDiff(q))
        X = ad_plant.CalcRelativeTransform(ctx, world, ee)
        c = R_WT.T @ X.rotation().matrix()[:, 2]
        h = np.array([2 * c[0] / (1 + c[2]), 2 * c[1] / (1 + c[2])])
        np.testing.assert_allclose(ExtractValue(h).ravel(), ht[i], atol=1e-12)
        np.testing.assert_allclose(ExtractGradient(h), Jt[i], atol=1e-10)
        z = X.translation()[2]
        np.testing.assert_allclose(ExtractGradient(np.array([z])), Jz[i], atol=1e-12)


def test_drake_bindings_match_batch(prob, prob_sq):
    """Drake's own evaluation of every binding (float and AutoDiff) matches the batch funcs."""
    q = prob.random_q(1, seed=3)[0]
    for p in (prob, prob_sq):
        for name, fn in (("cost", p.cost_batch), ("tilt", p.tilt_batch),
                         ("height", p.height_batch), ("clearance", p.clearance_batch)):
            b = p.bindings[name]
            v, J = fn(q[None])
            np.testing.assert_allclose(np.atleast_1d(p.prog.EvalBinding(b, q)),
                                       np.ravel(v), rtol=1e-12, atol=1e-12)
            ad = p.prog.EvalBinding(b, InitializeAutoDiff(q))
            np.testing.assert_allclose(ExtractGradient(np.atleast_1d(ad)),
                                       np.asarray(J).reshape(-1, 7), rtol=1e-10, atol=1e-12)


def test_residual_form_full_rank_squared_form_flat_on_manifold(prob, prob_sq):
    if not SnoptSolver().available():
        pytest.skip("SNOPT not available")
    r = SnoptSolver().Solve(prob.prog, prob.random_q(1, seed=7)[0])
    assert r.is_success()
    q = r.GetSolution(prob.q)[None]
    Jr = np.concatenate([prob.tilt_batch(q)[1], prob.height_batch(q)[1]], axis=1)[0]
    assert np.linalg.matrix_rank(Jr, tol=1e-6) == 3
    Js = np.concatenate([prob_sq.tilt_batch(q)[1], prob_sq.height_batch(q)[1]], axis=1)[0]
    assert np.abs(Js).max() < 1e-6


def test_tilt_residual_is_stereographic_and_excludes_flip(prob):
    Q = prob.random_q(20, seed=2)
    h, _ = prob.tilt_residual_batch(Q)
    zT = prob.X_WT.rotation().matrix()[:, 2]
    for q, hi in zip(Q, h):
        zE = prob.ee_pose(q).rotation().matrix()[:, 2]
        theta = np.arccos(np.clip(zE @ zT, -1, 1))
        assert np.linalg.norm(hi) == pytest.approx(2 * np.tan(theta / 2), rel=1e-9)
    # q = 0 points the approach axis straight up: the flipped branch, far from h = 0.
    h0, _ = prob.tilt_residual_batch(np.zeros((1, 7)))
    assert np.linalg.norm(h0) > 1e3


# ---------------------------------------------------------------------------- clearance
def _analytic_link_distances(prob, q):
    """Min over each link's collision spheres of (box SDF at the centre − radius)."""
    plant, ctx = prob.plant, prob.plant_context
    plant.SetPositions(ctx, q)
    qo = plant.get_geometry_query_input_port().Eval(ctx)
    insp = prob.scene_graph.model_inspector()
    half = 0.5 * np.array(TABLE_SIZE)
    center = np.array([TABLE_CENTER_X, 0.0, prob.table_height - half[2]])
    out = []
    for nm in ARM_LINKS:
        ds = []
        for gid in plant.GetCollisionGeometriesForBody(plant.GetBodyByName(nm)):
            r = insp.GetShape(gid).radius()
            u = np.abs(qo.GetPoseInWorld(gid).translation() - center) - half
            sdf = np.linalg.norm(np.maximum(u, 0)) + min(u.max(), 0.0)
            ds.append(sdf - r)
        out.append(min(ds))
    return np.array(out)


def test_clearance_clear_configuration(prob):
    q = np.zeros(7)  # straight up: every link well away from the table
    g, G = prob.clearance_batch(q[None])
    d = prob.clearance_margin - g[0]
    exact = _analytic_link_distances(prob, q)
    # Links farther than the influence distance are not queried and read as the cap.
    assert exact.max() > prob.clearance_influence
    np.testing.assert_allclose(d, np.minimum(exact, prob.clearance_influence), atol=1e-12)
    assert np.all(G[0][exact > prob.clearance_influence] == 0)
    assert exact.min() > 0.1
    chk = prob.check_particles(q[None])
    assert chk["clear"][0] and chk["within_limits"][0]
    assert not chk["satisfied"][0]  # placement equalities are violated at q = 0


def test_clearance_penetrating_configuration(prob):
    # Lean the straight arm 2 rad forward about joint 2 (the y axis): the distal links
    # dip below the table top (z = 0.2) over the table (x ∈ [0.35, 1.05]).
    q = np.array([0, 2.0, 0, 0, 0, 0, 0.0])
    p = prob.ee_pose(q).translation()
    assert p[2] < prob.table_height and TABLE_CENTER_X - 0.35 < p[0] < TABLE_CENTER_X + 0.35
    g, G = prob.clearance_batch(q[None])
    d = prob.clearance_margin - g[0]
    np.testing.assert_allclose(d, np.minimum(_analytic_link_distances(prob, q),
                                             prob.clearance_influence), atol=1e-12)
    assert d[-1] < 0 and d[0] > 0  # link 7 penetrates, link 1 does not
    assert np.all(G[0, 0, 1:] == 0)  # link 1 depends on joint 1 only
    J, Jn = _fd(prob.clearance_batch, q[None] + 1e-3)
    _assert_close(J, Jn)
    chk = prob.check_particles(q[None])
    assert not chk["satisfied"][0] and not chk["clear"][0]


def test_clearance_queries_agree_checker_vs_per_pair(prob):
    """CalcRobotClearance (C++ distances and Jacobians) against the per-pair Python query.

    Particles from the whole joint box, so some links penetrate the table and some are
    beyond the influence distance; both paths must give the same function.
    """
    pairs = make_arm_ik_problem(clearance_query="pairs")
    Q = np.vstack([prob.random_q(40, seed=21), [[0, 2.0, 0, 0, 0, 0, 0.0]]])
    g1, G1 = prob.clearance_batch(Q)
    g2, G2 = pairs.clearance_batch(Q)
    assert (g1 > 0).any() and (g1 == prob.clearance_margin - prob.clearance_influence).any()
    np.testing.assert_allclose(g1, g2, atol=1e-12)
    # Same Jacobian wherever the minimising sphere is unique (ties only at measure zero).
    np.testing.assert_allclose(G1, G2, atol=1e-9)
    J, Jn = _fd(pairs.clearance_batch, Q[:6])
    _assert_close(J, Jn)


def test_the_four_bindings_share_one_kinematics_pass_and_change_nothing():
    """Cost, tilt and clearance at the same Q: one pass; another Q: a new one. The
    results equal a fresh problem's (the kept pass is the same arrays)."""
    kept, fresh = make_arm_ik_problem(), make_arm_ik_problem()
    Q1 = kept.random_q(10, seed=4)
    Q2 = np.vstack([Q1[3:7], kept.random_q(3, seed=5)])
    computed = []
    inner = kept._kin._checker
    kept._kin._checker = lambda Z: (computed.append(Z.shape[0]), inner(Z))[1]
    kept.cost_batch(Q1)
    out = [kept.cost_batch(Q2), kept.clearance_batch(Q2), kept.tilt_batch(Q2)]
    assert computed == [10, 7]
    ref = [fresh.cost_batch(Q2), fresh.clearance_batch(Q2), fresh.tilt_batch(Q2)]
    for (v, J), (v0, J0) in zip(out, ref):
        np.testing.assert_array_equal(v, v0)
        np.testing.assert_array_equal(J, J0)


def test_clearance_query_options_raise():
    with pytest.raises(ValueError, match="clearance_query must be one of"):
        make_arm_ik_problem(clearance_query="fcl")
    with pytest.raises(ValueError, match="clearance_influence must be finite and > "):
        make_arm_ik_problem(clearance_influence=float("inf"))
    with pytest.raises(ValueError, match="clearance_influence must be finite and > "):
        make_arm_ik_problem(clearance_margin=0.05, clearance_influence=0.04)


# ---------------------------------------------------------------------------- helpers
def test_pose_errors_and_draw(prob):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e = prob.pose_errors(np.zeros((1, 7)))[0]
    pT = prob.X_WT.translation()
    assert e[1] == pytest.approx(np.linalg.norm(pT - [0, 0, EE_HEIGHT_AT_ZERO]), rel=1e-12)
    assert e[0] == pytest.approx(np.pi, abs=1e-9)  # EE up vs target RotX(π)
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    prob.draw_arm(ax, np.zeros(7))
    xs, ys, zs = ax.lines[0].get_data_3d()
    assert len(zs) == 9 and zs[-1] == pytest.approx(EE_HEIGHT_AT_ZERO)
    plt.close(fig)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="constraint_form"):
        make_arm_ik_problem(constraint_form="huber")
    with pytest.raises(ValueError, match="weights"):
        make_arm_ik_problem(weights=(1, 1, 1))
    with pytest.raises(ValueError, match="clearance_margin"):
        make_arm_ik_problem(clearance_margin=-0.1)
    with pytest.raises(ValueError, match="table_height"):
        make_arm_ik_problem(table_height=float("nan"))
    with pytest.raises(TypeError, match="RigidTransform"):
        make_arm_ik_problem(target=np.eye(4))


def test_bad_particle_shape_raises(prob):
    with pytest.raises(ValueError, match=r"\(n, 7\)"):
        prob.cost_batch(np.zeros((3, 6)))


def test_fk_timing_double_faster_than_autodiff():
    t = fk_timing(n=100)
    print(f"\nFK + Jacobian per particle: double {t['double_us_per_particle']:.1f} us, "
          f"AutoDiffXd {t['autodiff_us_per_particle']:.1f} us")
    assert 0 < t["double_us_per_particle"] < t["autodiff_us_per_particle"]


# ---------------------------------------------------------------------------- SNOPT
def test_snopt_solves_from_several_starts(prob):
    if not SnoptSolver().available():
        pytest.skip("SNOPT not available")
    solver = SnoptSolver()
    at_target = 0
    for q0 in prob.random_q(4, seed=1):
        r = solver.Solve(prob.prog, q0)
        if not r.is_success():
            continue
        q = r.GetSolution(prob.q)
        assert prob.prog.CheckSatisfied(prob.prog.GetAllConstraints(), q, tol=1e-6)
        chk = prob.check_particles(q[None], tol=1e-6)
        assert chk["satisfied"][0] and chk["equality_residual"][0] < 1e-6
        assert chk["min_clearance"][0] >= prob.clearance_margin - 1e-6
        if r.get_optimal_cost() < 1e-10:
            at_target += 1
            np.testing.assert_allclose(prob.pose_errors(q[None])[0], 0, atol=1e-5)
    assert at_target >= 2


def test_export_meshcat_html(prob, tmp_path):
    """Optional helper: a local (localhost) Meshcat server, exported as static HTML."""
    path = prob.export_meshcat_html(prob.random_q(2, seed=0), str(tmp_path / "arm.html"))
    text = open(path).read()
    assert len(text) > 10_000 and "meshcat" in text.lower()
