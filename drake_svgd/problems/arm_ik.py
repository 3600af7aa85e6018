"""Arm inverse kinematics over an SE(3) Gaussian with placement constraints (paper Sec. V-B).

The target density is ``p(q) ∝ exp(-α f(q))`` with

    f(q) = ‖log(X_WE(q)⁻¹ X_WT)‖²_W,

the squared weighted norm of the *exact* SE(3) logarithm (twist ordered ``[ω; ρ]`` like
Drake's spatial vectors, ``ρ = V(ω)⁻¹ p``), so ``exp(-α f)`` is a Gaussian on SE(3) centred
on the target ``X_WT``. It is restricted to placement poses:

* tilt: the approach axis ``+z_E`` points along the target's approach axis. The residual is
  the stereographic projection of ``c = R_TW z_E`` (the approach axis seen from the target),
  ``h_tilt = 2 (c_x, c_y) / (1 + c_z)``, ``‖h_tilt‖ = 2 tan(θ/2)`` for tilt angle θ. It is
  smooth, has full-rank Jacobian on its zero set, and vanishes only at θ = 0: the flipped
  branch (axis opposite to the target's), where ``(c_x, c_y)`` alone would also vanish and
  a rotation log is discontinuous, is *not* a solution.
* height: ``p_WE_z − (table_height + height_offset) = 0``.
* joint limits (bounding box from the plant) and a clearance inequality, one row per arm
  link: ``margin − min(signed distance(link, table), influence) ≤ 0`` from SceneGraph
  (``SceneGraphCollisionChecker.CalcRobotClearance``, arm-table pairs only; distances and
  their q-Jacobians computed in C++).

``constraint_form="squared"`` replaces the two vector residuals by the paper's squared norms
``‖h_tilt‖²`` and ``dz²`` (zero gradient on the manifold; kept for comparison only).

All Jacobians use the double plant (``CalcJacobianSpatialVelocity``) and the analytic
derivative of the SE(3) log, ``∂ξ/∂q = −J_l(ξ)⁻¹ J_E^E(q)`` (left-perturbation:
``X_ET(q + dq) = exp(−[J_E^E dq]) X_ET``), which :func:`fk_timing` shows is several times
cheaper than an AutoDiffXd plant.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Optional, Sequence, Tuple, Union

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.geometry import SceneGraph
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.solvers import MathematicalProgram
from pydrake.systems.framework import DiagramBuilder

from ..geometry import hat, se3_left_jacobian, se3_log, so3_log
from . import _check_particles

__all__ = [
    "ArmIkProblem",
    "make_arm_ik_problem",
    "build_arm_scene",
    "fk_timing",
    "make_collision_checker",
    "CLEARANCE_QUERIES",
    "MODELS_DIR",
    "models_dir",
    "IIWA_URDF",
    "TABLE_SDF",
    "ARM_LINKS",
    "EE_FRAME",
    "DEFAULT_TABLE_HEIGHT",
    "DEFAULT_HEIGHT_OFFSET",
    "TABLE_CENTER_X",
    "TABLE_SIZE",
]

def models_dir() -> str:
    """The directory of the robot and scene models (``models/`` of the project).

    An installed package carries them as ``drake_svgd/models`` (package data, found with
    ``importlib.resources``); a source checkout run in place has them at the top level.
    """
    from importlib.resources import files
    shipped = files("drake_svgd") / "models"
    if shipped.is_dir():
        return os.fspath(shipped)
    return os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", "models"))


MODELS_DIR = models_dir()
IIWA_URDF = os.path.join(MODELS_DIR, "iiwa14", "iiwa14_primitive.urdf")
TABLE_SDF = os.path.join(MODELS_DIR, "table.sdf")

ARM_LINKS = tuple(f"iiwa_link_{i}" for i in range(1, 8))
EE_FRAME = "iiwa_link_ee"
#: Table top height above the robot's mounting plane (world z = 0) [m].
DEFAULT_TABLE_HEIGHT = 0.20
#: End-effector height above the table top at placement [m].
DEFAULT_HEIGHT_OFFSET = 0.15
#: x of the table's centre (the box spans x ∈ [0.35, 1.05], y ∈ [-0.6, 0.6]) [m].
TABLE_CENTER_X = 0.70
#: Box size (x, y, z) as written in models/table.sdf [m].
TABLE_SIZE = (0.7, 1.2, 0.8)
_DEFAULT_TARGET_XY = (0.60, 0.0)


# ----------------------------------------------------------------------------------------
# Scene
# ----------------------------------------------------------------------------------------
def _add_scene_models(plant: MultibodyPlant, scene_graph: SceneGraph, table_height: float,
                      arm_self_collisions: bool) -> None:
    """Load the arm and the table into ``plant`` (not yet finalized), weld and filter."""
    from pydrake.geometry import CollisionFilterDeclaration, GeometrySet

    parser = Parser(plant)
    parser.AddModels(IIWA_URDF)
    parser.AddModels(TABLE_SDF)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("table_top"),
                     RigidTransform([TABLE_CENTER_X, 0.0, float(table_height)]))
    plant.Finalize()
    base = plant.GetBodyByName("iiwa_link_0")
    table = plant.GetBodyByName("table_top")
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeBetween(
            GeometrySet(plant.GetCollisionGeometriesForBody(base)),
            GeometrySet(plant.GetCollisionGeometriesForBody(table))))
    if not arm_self_collisions:
        arm = [g for nm in ("iiwa_link_0",) + ARM_LINKS
               for g in plant.GetCollisionGeometriesForBody(plant.GetBodyByName(nm))]
        scene_graph.collision_filter_manager().Apply(
            CollisionFilterDeclaration().ExcludeWithin(GeometrySet(arm)))


def build_arm_scene(builder: DiagramBuilder, table_height: float = DEFAULT_TABLE_HEIGHT,
                    arm_self_collisions: bool = True) -> Tuple[MultibodyPlant, SceneGraph]:
    """Add the iiwa14 (world-welded base) and the table (top at ``table_height``) to ``builder``.

    Plain file paths are used (no ``package://``), so nothing is fetched. Collisions between
    the base ``iiwa_link_0`` and the table are filtered explicitly (both are welded to the
    world, which Drake filters as well); adjacent arm links are filtered by the plant.
    ``arm_self_collisions=False`` also filters every arm-arm pair (the IK problem only
    constrains arm-table clearance, and this makes the pairwise distance query ~4x cheaper).
    """
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.0)
    _add_scene_models(plant, scene_graph, table_height, arm_self_collisions)
    return plant, scene_graph


def make_collision_checker(table_height: float = DEFAULT_TABLE_HEIGHT):
    """A ``SceneGraphCollisionChecker`` on the arm scene that sees only arm-table pairs.

    The robot is the iiwa14 model instance, the table the environment; every arm-arm body
    pair is filtered in the checker (the problem has no self-collision constraint, and
    each extra pair costs a distance query). Its ``plant()``/``model()`` are the scene.
    """
    from pydrake.planning import RobotDiagramBuilder, SceneGraphCollisionChecker

    rb = RobotDiagramBuilder(time_step=0.0)
    _add_scene_models(rb.plant(), rb.scene_graph(), table_height, arm_self_collisions=True)
    plant = rb.plant()
    robot = plant.GetBodyByName(ARM_LINKS[0]).model_instance()
    checker = SceneGraphCollisionChecker(model=rb.Build(), robot_model_instances=[robot],
                                         edge_step_size=0.05, env_collision_padding=0.0,
                                         self_collision_padding=0.0)
    arm = [plant.GetBodyByName(nm).index() for nm in ("iiwa_link_0",) + ARM_LINKS]
    for i, bi in enumerate(arm):
        for bj in arm[i + 1:]:
            checker.SetCollisionFilteredBetween(bi, bj, True)
    return checker


# ----------------------------------------------------------------------------------------
# Kinematics and clearance, one pass per particle set (cost, residuals and clearance are
# evaluated at the same Z: the last pass is kept)
# ----------------------------------------------------------------------------------------
#: Clearance queries. "checker": one ``SceneGraphCollisionChecker.CalcRobotClearance`` per
#: particle (distances *and* their q-Jacobians computed in C++; the EE pose is then read
#: from the checker's context, whose kinematics that call has already updated). "pairs":
#: one ``ComputeSignedDistancePairClosestPoints`` per (sphere, table) pair from Python, with
#: the Jacobian shifted from the EE's (slower; an independent check of "checker").
CLEARANCE_QUERIES = ("checker", "pairs")


class _ArmEvaluation:
    """Per particle: X_WE, its spatial Jacobian in world, and the per-link table clearance.

    Returns ``R_WE (n, 3, 3), p_WE (n, 3), J_W (n, 6, 7)`` (rows [ω_WE_W; v_WE_W]) and
    ``d (n, L)``, ``dd (n, L, 7)``: per link the smallest signed distance to the table,
    capped at ``influence`` (pairs farther than it are not queried; their row is the cap
    with zero gradient), and its derivative.
    """

    def __init__(self, plant: MultibodyPlant, plant_context, scene_graph: SceneGraph,
                 checker, query: str, influence: float):
        self.plant = plant
        self.context = plant_context
        self.ee = plant.GetFrameByName(EE_FRAME)
        self.world = plant.world_frame()
        self.checker = checker
        self.query = query
        self.influence = float(influence)
        self.nq = plant.num_positions()
        self.num_links = len(ARM_LINKS)
        self._zero = np.zeros(3)
        self._last_Q: Optional[np.ndarray] = None
        self._last: Optional[Tuple[np.ndarray, ...]] = None
        # Body index -> link row (-1: not an arm link), as an array: looking BodyIndex
        # objects up in a dict costs ~1 us each through pybind.
        self._link_of_body = np.full(plant.num_bodies(), -1, dtype=int)
        for li, nm in enumerate(ARM_LINKS):
            self._link_of_body[int(plant.GetBodyByName(nm).index())] = li
        for li, nm in enumerate(ARM_LINKS):
            joint = plant.GetJointByName(f"iiwa_joint_{li + 1}")
            if joint.position_start() != li or joint.child_body().name() != nm:
                raise RuntimeError(f"unexpected kinematic chain at {nm}; the clearance "
                                   "Jacobian assumes joint i moves iiwa_link_i and all later "
                                   "links")
        self._setup_pairs(scene_graph)

    def _setup_pairs(self, scene_graph: SceneGraph) -> None:
        # Per pair, which side (A or B) is the arm is fixed here, once: reading GeometryIds
        # from a result costs ~5 µs each in pybind.
        plant, ctx = self.plant, self.context
        table_body = plant.GetBodyByName("table_top")
        table_ids = list(plant.GetCollisionGeometriesForBody(table_body))
        inspector = scene_graph.model_inspector()
        X_WB_table = table_body.EvalPoseInWorld(ctx)  # welded: constant
        self.pairs = []  # (link index, arm id, table id, arm_is_A, R_WG_table, p_WG_table)
        qo0 = plant.get_geometry_query_input_port().Eval(ctx)
        for li, nm in enumerate(ARM_LINKS):
            for gid in plant.GetCollisionGeometriesForBody(plant.GetBodyByName(nm)):
                for tid in table_ids:
                    X = X_WB_table @ inspector.GetPoseInFrame(tid)
                    arm_is_A = qo0.ComputeSignedDistancePairClosestPoints(gid, tid).id_A == gid
                    self.pairs.append((li, gid, tid, arm_is_A, X.rotation().matrix().copy(),
                                       X.translation().copy()))
        self.col_mask = np.tril(np.ones((self.num_links, self.nq), dtype=bool))

    def __call__(self, Q: np.ndarray) -> Tuple[np.ndarray, ...]:
        """All five arrays at the rows of ``Q``, computed once for the four bindings.

        The cost, the two residuals and the clearance are evaluated at the same ``Q`` one
        after the other, so the last call's arrays are kept (one entry).
        """
        if self._last_Q is not None and self._last_Q.shape == Q.shape and np.array_equal(
                self._last_Q, Q):
            return self._last
        out = (self._checker if self.query == "checker" else self._pairs)(Q)
        self._last_Q = Q.copy()
        self._last = out
        return out

    def _checker(self, Q: np.ndarray) -> Tuple[np.ndarray, ...]:
        n, nq, L = Q.shape[0], Q.shape[1], self.num_links
        R = np.empty((n, 3, 3))
        p = np.empty((n, 3))
        J = np.empty((n, 6, nq))
        checker, ee, world, zero, infl = self.checker, self.ee, self.world, self._zero, \
            self.influence
        ctx = checker.plant_context()
        calc_jac = self.plant.CalcJacobianSpatialVelocity
        kV = JacobianWrtVariable.kV
        dist, jac, body, count = [], [], [], np.zeros(n, dtype=int)
        for i in range(n):
            rc = checker.CalcRobotClearance(Q[i], infl)
            M = ee.CalcPoseInWorld(ctx).GetAsMatrix34()  # kinematics updated by the query
            R[i] = M[:, :3]
            p[i] = M[:, 3]
            J[i] = calc_jac(ctx, kV, ee, zero, world, world)
            k = rc.size()
            if k:
                count[i] = k
                dist.append(rc.distances())
                jac.append(rc.jacobians())
                body += rc.robot_indices()
        d = np.full((n, L), infl)
        dd = np.zeros((n, L, nq))
        if dist:
            dist = np.concatenate(dist)
            jac = np.concatenate(jac, axis=0)
            owner = np.repeat(np.arange(n), count)
            link = self._link_of_body[np.fromiter(map(int, body), dtype=int,
                                                  count=len(body))]
            # Per (particle, link) the row of the smallest distance: sort by distance, keep
            # the first of each group.
            order = np.lexsort((dist, link, owner))
            key = owner[order] * L + link[order]
            first = order[np.r_[True, key[1:] != key[:-1]]]
            keep = first[dist[first] < infl]
            d[owner[keep], link[keep]] = dist[keep]
            dd[owner[keep], link[keep]] = jac[keep]
        return R, p, J, d, dd

    def _pairs(self, Q: np.ndarray) -> Tuple[np.ndarray, ...]:
        n, nq, L = Q.shape[0], Q.shape[1], self.num_links
        R = np.empty((n, 3, 3))
        p_WE = np.empty((n, 3))
        J = np.empty((n, 6, nq))
        plant, ctx, ee, world, zero = self.plant, self.context, self.ee, self.world, self._zero
        kV = JacobianWrtVariable.kV
        query_port = plant.get_geometry_query_input_port()
        d = np.full((n, L), np.inf)
        nC = np.zeros((n, L, 3))  # normal pointing from the table to the arm
        pC = np.zeros((n, L, 3))  # arm witness point in world
        for i in range(n):
            plant.SetPositions(ctx, Q[i])
            X = ee.CalcPoseInWorld(ctx)
            R[i] = X.rotation().matrix()
            p_WE[i] = X.translation()
            J[i] = plant.CalcJacobianSpatialVelocity(ctx, kV, ee, zero, world, world)
            qo = query_port.Eval(ctx)
            di = d[i]
            best = [None] * L
            for pr in self.pairs:
                sd = qo.ComputeSignedDistancePairClosestPoints(pr[1], pr[2])
                dist = sd.distance
                li = pr[0]
                if dist < di[li]:
                    di[li] = dist
                    best[li] = (sd, pr)
            for li, (sd, pr) in enumerate(best):
                nh = sd.nhat_BA_W
                if pr[3]:  # arm is A: C_A = C_B + d n̂_BA
                    pC[i, li] = pr[4] @ sd.p_BCb + pr[5] + sd.distance * nh
                    nC[i, li] = nh
                else:  # arm is B: C_B = C_A − d n̂_BA
                    pC[i, li] = pr[4] @ sd.p_ACa + pr[5] - sd.distance * nh
                    nC[i, li] = -nh
        # ∂d/∂q = n̂_arm · J_v_WC(q) at the arm witness C, J_v_WC shifted from the EE spatial
        # Jacobian (serial revolute chain: column j of link i is a_j × (p_WC − o_j) for
        # j ≤ i, 0 otherwise): J_v_WC[:, :, j] = J_vE[:, j] + a_j × (p_WC − p_WE).
        r = pC - p_WE[:, None, :]  # (n, L, 3)
        a = np.transpose(J[:, :3, :], (0, 2, 1))  # (n, nq, 3) joint axes in world
        shift = np.cross(a[:, None, :, :], r[:, :, None, :])  # (n, L, nq, 3)
        Jv = np.transpose(J[:, 3:, :], (0, 2, 1))[:, None] + shift
        dd = np.einsum("nlk,nljk->nlj", nC, Jv) * self.col_mask[None]
        far = d >= self.influence
        d[far] = self.influence
        dd[far] = 0.0
        return R, p_WE, J, d, dd


def _pointwise(batch: Callable, m: int, is_cost: bool) -> Callable:
    """A Drake per-point evaluator (float or AutoDiffXd arrays) from a batch function."""

    def f(z):
        z = np.asarray(z)
        if z.dtype == object:
            zv = ExtractValue(z).reshape(-1)
            dz = ExtractGradient(z).reshape(zv.shape[0], -1)
            v, Jv = batch(zv[None, :])
            v = np.asarray(v, float).reshape(m)
            Jv = np.asarray(Jv, float).reshape(m, zv.shape[0])
            out = InitializeAutoDiff(v.reshape(m, 1), Jv @ dz)[:, 0]
            return out[0] if is_cost else out
        v, _ = batch(np.asarray(z, float).reshape(1, -1))
        v = np.asarray(v, float).reshape(m)
        return float(v[0]) if is_cost else v

    return f


# ----------------------------------------------------------------------------------------
# The problem
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ArmIkProblem:
    """The arm IK program and everything needed to evaluate, check and draw its particles.

    Attributes
    ----------
    prog, q : the MathematicalProgram and its 7 joint-angle variables.
    plant, plant_context, diagram, diagram_context, scene_graph : the Drake scene (double).
    X_WT : target pose; ``place_height`` = table_height + height_offset.
    cost_batch, tilt_batch, height_batch, clearance_batch : ``Z (n, 7) -> (values, jac)``.
        ``tilt_batch``/``height_batch`` follow ``constraint_form``; the residual versions
        are always available as ``tilt_residual_batch``/``height_residual_batch``.
    bindings : name -> Binding for "cost", "tilt", "height", "joint_limits", "clearance".
    checker : the ``SceneGraphCollisionChecker`` whose model is this scene (``plant`` is
        its plant).
    """

    prog: MathematicalProgram
    q: np.ndarray
    plant: MultibodyPlant
    plant_context: Any
    diagram: Any
    diagram_context: Any
    scene_graph: SceneGraph
    X_WT: RigidTransform
    table_height: float
    height_offset: float
    clearance_margin: float
    clearance_influence: float
    clearance_query: str
    weights: np.ndarray
    constraint_form: str
    q_lower: np.ndarray
    q_upper: np.ndarray
    cost_batch: Callable
    tilt_batch: Callable
    height_batch: Callable
    clearance_batch: Callable
    tilt_residual_batch: Callable
    height_residual_batch: Callable
    bindings: Dict[str, Any]
    checker: Any = field(repr=False)
    _kin: _ArmEvaluation = field(repr=False)

    @property
    def place_height(self) -> float:
        return self.table_height + self.height_offset

    @property
    def num_q(self) -> int:
        return int(self.q.shape[0])

    def ee_pose(self, q: Sequence[float]) -> RigidTransform:
        """X_WE at one configuration."""
        q = _check_particles(q, self.num_q, "q")[0]
        self.plant.SetPositions(self.plant_context, q)
        return self.plant.GetFrameByName(EE_FRAME).CalcPoseInWorld(self.plant_context)

    def random_q(self, n: int, seed: Optional[int] = None) -> np.ndarray:
        """``n`` uniform samples from the joint box (for initial particles)."""
        rng = np.random.default_rng(seed)
        return rng.uniform(self.q_lower, self.q_upper, size=(int(n), self.num_q))

    def end_effector_poses(self, Q: np.ndarray):
        """(R_WE (n, 3, 3), p_WE (n, 3)): the end effector's pose at each joint vector."""
        Q = _check_particles(Q, self.num_q, "Q")
        R, p = self._kin(Q)[:2]
        return R, p

    def pose_errors(self, Q: np.ndarray) -> np.ndarray:
        """(n, 2): rotation angle [rad] and position distance [m] of X_WE from X_WT.

        The two axes of the paper's Fig. (particles' distance to the mode).
        """
        Q = _check_particles(Q, self.num_q, "Q")
        R, p = self._kin(Q)[:2]
        R_TE = np.einsum("ji,njk->nik", self.X_WT.rotation().matrix(), R)
        ang = np.linalg.norm(so3_log(R_TE), axis=1)
        dist = np.linalg.norm(p - self.X_WT.translation()[None], axis=1)
        return np.stack([ang, dist], axis=1)

    def check_particles(self, Q: np.ndarray, tol: float = 1e-6) -> Dict[str, np.ndarray]:
        """Per-particle feasibility: Drake's CheckSatisfied on all constraints, joint box,
        max equality residual (residual form, whatever ``constraint_form``), min clearance."""
        Q = _check_particles(Q, self.num_q, "Q")
        if not (tol >= 0):
            raise ValueError(f"tol must be >= 0, got {tol}")
        cons = self.prog.GetAllConstraints()
        sat = np.array([bool(self.prog.CheckSatisfied(cons, q, tol)) for q in Q])
        within = np.all((Q >= self.q_lower - tol) & (Q <= self.q_upper + tol), axis=1)
        ht, _ = self.tilt_residual_batch(Q)
        hz, _ = self.height_residual_batch(Q)
        eq = np.max(np.abs(np.concatenate([ht, hz], axis=1)), axis=1)
        g, _ = self.clearance_batch(Q)
        min_clear = self.clearance_margin - np.max(g, axis=1)
        return {"satisfied": sat, "within_limits": within, "equality_residual": eq,
                "min_clearance": min_clear, "clear": min_clear >= self.clearance_margin - tol}

    def link_origins(self, q: Sequence[float]) -> np.ndarray:
        """(9, 3) world positions of iiwa_link_0 … iiwa_link_7 and the EE frame origins."""
        q = _check_particles(q, self.num_q, "q")[0]
        self.plant.SetPositions(self.plant_context, q)
        names = ("iiwa_link_0",) + ARM_LINKS + (EE_FRAME,)
        return np.array([self.plant.GetFrameByName(nm).CalcPoseInWorld(
            self.plant_context).translation() for nm in names])

    def draw_arm(self, ax, q: Sequence[float], color: str = "C0", alpha: float = 1.0,
                 draw_table: bool = True, draw_target: bool = True):
        """Stick drawing of the arm (joint origins), EE approach axis and table on a 3D axis."""
        P = self.link_origins(q)
        ax.plot(P[:, 0], P[:, 1], P[:, 2], "-o", color=color, alpha=alpha, lw=3, ms=3)
        X = self.ee_pose(q)
        a = X.translation() + 0.08 * X.rotation().matrix()[:, 2]
        ax.plot(*np.stack([X.translation(), a], 1), color="k", alpha=alpha, lw=1)
        if draw_table:
            cx, (sx, sy, _) = TABLE_CENTER_X, TABLE_SIZE
            xs = cx + 0.5 * sx * np.array([-1, 1, 1, -1, -1])
            ys = 0.5 * sy * np.array([-1, -1, 1, 1, -1])
            ax.plot(xs, ys, np.full(5, self.table_height), color="saddlebrown", lw=1)
        if draw_target:
            pT = self.X_WT.translation()
            ax.scatter([pT[0]], [pT[1]], [pT[2]], color="r", marker="x")
        return ax

    def export_meshcat_html(self, qs: np.ndarray, path: str) -> str:
        """Write a self-contained Meshcat HTML page of configurations ``qs`` (n, 7), ghosted
        over the scene (:func:`drake_svgd.pictures.show_configurations_in_meshcat`, on a
        local Meshcat server); returns path."""
        from ..pictures import export_meshcat_html, show_configurations_in_meshcat

        Q = _check_particles(qs, self.num_q, "qs")
        meshcat = show_configurations_in_meshcat(self.plant, self.scene_graph, Q)
        return export_meshcat_html(meshcat, path)


def _weights_matrix(weights) -> np.ndarray:
    W = np.asarray(weights, dtype=float)
    if W.shape == (6,):
        if not np.all(np.isfinite(W)) or np.any(W <= 0):
            raise ValueError(f"weights must be 6 positive finite numbers, got {W}")
        return np.diag(W)
    if W.shape == (6, 6):
        if not np.allclose(W, W.T) or np.any(np.linalg.eigvalsh(0.5 * (W + W.T)) <= 0):
            raise ValueError("a 6x6 weight matrix must be symmetric positive definite")
        return 0.5 * (W + W.T)
    raise ValueError(f"weights must have shape (6,) or (6, 6) ([ω; ρ] order), got {W.shape}")


def make_arm_ik_problem(
    target: Optional[RigidTransform] = None,
    table_height: float = DEFAULT_TABLE_HEIGHT,
    height_offset: float = DEFAULT_HEIGHT_OFFSET,
    clearance_margin: float = 0.02,
    weights: Union[Sequence[float], np.ndarray] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
    constraint_form: str = "residual",
    vectorized: bool = True,
    clearance_query: str = "checker",
    clearance_influence: float = 0.1,
) -> ArmIkProblem:
    """Build the SE(3)-Gaussian arm IK program with placement constraints (paper Sec. V-B).

    Parameters
    ----------
    target : X_WT, default ``(0.6, 0, table_height + height_offset)`` with the approach axis
        pointing down (``RotX(π)``) — reachable and feasible for the placement constraints.
    table_height : world z of the table top [m] (robot mounted at z = 0).
    height_offset : EE height above the table top required by the placement constraint [m].
    clearance_margin : minimum signed distance of every arm link (1..7) to the table [m].
    weights : W of ``‖ξ‖²_W``, 6 diagonal entries or a 6x6 SPD matrix, order ``[ω; ρ]``.
    constraint_form : "residual" (vector residuals, full rank) or "squared" (paper's form).
    vectorized : attach batch evaluators via ``drake_svgd.evaluators`` (True) or plain Drake
        per-point costs/constraints built from the same batch functions (False).
    clearance_query : one of :data:`CLEARANCE_QUERIES` (same values, different speed).
    clearance_influence : distances are queried up to this [m] (finite: an infinite
        influence distance aborts this Drake version); a link farther away reads as this
        value, so it must exceed ``clearance_margin``.
    """
    for name, val in (("table_height", table_height), ("height_offset", height_offset),
                      ("clearance_margin", clearance_margin)):
        if not isinstance(val, (int, float, np.floating, np.integer)) or not math.isfinite(val):
            raise ValueError(f"{name} must be a finite number, got {val!r}")
    if clearance_margin < 0:
        raise ValueError(f"clearance_margin must be >= 0, got {clearance_margin}")
    if clearance_query not in CLEARANCE_QUERIES:
        raise ValueError(f"clearance_query must be one of {CLEARANCE_QUERIES}, got "
                         f"{clearance_query!r}")
    if not (isinstance(clearance_influence, (int, float)) and math.isfinite(clearance_influence)
            and clearance_influence > clearance_margin):
        raise ValueError(f"clearance_influence must be finite and > clearance_margin "
                         f"({clearance_margin}), got {clearance_influence!r}")
    if constraint_form not in ("residual", "squared"):
        raise ValueError("constraint_form must be 'residual' or 'squared', "
                         f"got {constraint_form!r}")
    if target is not None and not isinstance(target, RigidTransform):
        raise TypeError(f"target must be a pydrake RigidTransform or None, got {type(target)}")
    W = _weights_matrix(weights)
    table_height, height_offset = float(table_height), float(height_offset)
    clearance_margin = float(clearance_margin)
    z_place = table_height + height_offset
    X_WT = target if target is not None else RigidTransform(
        RotationMatrix.MakeXRotation(np.pi), [*_DEFAULT_TARGET_XY, z_place])

    checker = make_collision_checker(table_height)
    diagram = checker.model()
    plant, scene_graph = diagram.plant(), diagram.scene_graph()
    diagram_context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyContextFromRoot(diagram_context)
    nq = plant.num_positions()
    kin = _ArmEvaluation(plant, plant_context, scene_graph, checker, clearance_query,
                         clearance_influence)

    R_WT = X_WT.rotation().matrix().copy()
    p_WT = X_WT.translation().copy()

    # ---- cost ---------------------------------------------------------------------------
    def cost_batch(Z: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """f = ξᵀWξ with ξ = log(X_WE⁻¹ X_WT); ∂ξ/∂q = −J_l(ξ)⁻¹ J_E^E."""
        Z = _check_particles(Z, nq, "Z")
        R, p, J = kin(Z)[:3]
        R_EW = np.transpose(R, (0, 2, 1))
        R_ET = R_EW @ R_WT
        p_ET = np.einsum("nij,nj->ni", R_EW, p_WT[None] - p)
        xi = se3_log(R_ET, p_ET)
        J_E = np.concatenate([R_EW @ J[:, :3], R_EW @ J[:, 3:]], axis=1)
        dxi = -np.linalg.solve(se3_left_jacobian(xi), J_E)
        Wxi = xi @ W
        return np.einsum("ni,ni->n", Wxi, xi), 2.0 * np.einsum("ni,nij->nj", Wxi, dxi)

    # ---- placement residuals --------------------------------------------------------------
    def tilt_residual_batch(Z: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """h = 2 (c_x, c_y)/(1 + c_z), c = R_TW z_E: zero only when z_E = z_T."""
        Z = _check_particles(Z, nq, "Z")
        R, _, J = kin(Z)[:3]
        zE = R[:, :, 2]
        c = zE @ R_WT  # rows: R_TW z_E
        dc = -np.einsum("ji,njk,nkl->nil", R_WT, hat(zE), J[:, :3])  # R_TW (ω × z_E)
        s = np.maximum(1.0 + c[:, 2], 1e-12)
        h = 2.0 * c[:, :2] / s[:, None]
        # Far hemisphere: same function on the unit sphere, written as magnitude 2 tan(θ/2)
        # times direction so that the exact flip (c = −z, where c_xy/(1 + c_z) is 0/0)
        # reads as a huge residual rather than ~0.
        far = c[:, 2] <= 0.0
        if np.any(far):
            rho = np.hypot(c[far, 0], c[far, 1])
            u = np.where(rho[:, None] > 1e-300, c[far, :2] / np.maximum(rho, 1e-300)[:, None],
                         np.array([1.0, 0.0]))
            h[far] = (2.0 * np.sqrt((1.0 - c[far, 2]) / s[far]))[:, None] * u
        dh = np.zeros((Z.shape[0], 2, 3))
        dh[:, 0, 0] = dh[:, 1, 1] = 2.0 / s
        dh[:, :, 2] = -2.0 * c[:, :2] / (s**2)[:, None]
        return h, dh @ dc

    def height_residual_batch(Z: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """h = p_WE_z − (table_height + height_offset)."""
        Z = _check_particles(Z, nq, "Z")
        _, p, J = kin(Z)[:3]
        return (p[:, 2] - z_place)[:, None], J[:, 5:6, :].copy()

    def _squared(res: Callable) -> Callable:
        def sq(Z: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
            h, dh = res(Z)
            return (np.sum(h**2, axis=1, keepdims=True),
                    2.0 * np.einsum("ni,nij->nj", h, dh)[:, None])
        sq.__doc__ = f"‖·‖² of {res.__name__} (paper's form; zero gradient on the manifold)."
        return sq

    if constraint_form == "residual":
        tilt_batch, height_batch, m_tilt = tilt_residual_batch, height_residual_batch, 2
    else:
        tilt_batch, height_batch, m_tilt = (_squared(tilt_residual_batch),
                                            _squared(height_residual_batch), 1)

    # ---- clearance -------------------------------------------------------------------------
    def clearance_batch(Z: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """g_i = margin − min(signed distance(link i, table), influence), links 1..7."""
        Z = _check_particles(Z, nq, "Z")
        d, dd = kin(Z)[3:]
        return clearance_margin - d, -dd

    # ---- program ---------------------------------------------------------------------------
    prog = MathematicalProgram()
    q = prog.NewContinuousVariables(nq, "q")
    lower = plant.GetPositionLowerLimits().copy()
    upper = plant.GetPositionUpperLimits().copy()
    bindings: Dict[str, Any] = {}
    bindings["joint_limits"] = prog.AddBoundingBoxConstraint(lower, upper, q)
    bindings["joint_limits"].evaluator().set_description("joint_limits")
    n_links = len(ARM_LINKS)
    z2, inf7 = np.zeros, np.full(n_links, np.inf)
    specs = [("tilt", tilt_batch, z2(m_tilt), z2(m_tilt)),
             ("height", height_batch, z2(1), z2(1)),
             ("clearance", clearance_batch, -inf7, z2(n_links))]
    if vectorized:
        from drake_svgd.evaluators import AddVectorizedConstraint, AddVectorizedCost

        bindings["cost"] = AddVectorizedCost(prog, cost_batch, q, description="se3_log_cost")
        for name, fn, lb, ub in specs:
            bindings[name] = AddVectorizedConstraint(prog, fn, lb, ub, q, description=name)
    else:
        bindings["cost"] = prog.AddCost(_pointwise(cost_batch, 1, True), q,
                                        description="se3_log_cost")
        for name, fn, lb, ub in specs:
            bindings[name] = prog.AddConstraint(_pointwise(fn, lb.shape[0], False), lb, ub, q,
                                                description=name)

    return ArmIkProblem(
        prog=prog, q=q, plant=plant, plant_context=plant_context, diagram=diagram,
        diagram_context=diagram_context, scene_graph=scene_graph, X_WT=X_WT,
        table_height=table_height, height_offset=height_offset,
        clearance_margin=clearance_margin, clearance_influence=float(clearance_influence),
        clearance_query=clearance_query, weights=W, constraint_form=constraint_form,
        q_lower=lower, q_upper=upper, cost_batch=cost_batch, tilt_batch=tilt_batch,
        height_batch=height_batch, clearance_batch=clearance_batch,
        tilt_residual_batch=tilt_residual_batch, height_residual_batch=height_residual_batch,
        bindings=bindings, checker=checker, _kin=kin)


# ----------------------------------------------------------------------------------------
# Timing: double plant + analytic Jacobian vs AutoDiffXd plant
# ----------------------------------------------------------------------------------------
def fk_timing(n: int = 200, seed: int = 0) -> Dict[str, float]:
    """µs per particle for X_WE + its 6x7 Jacobian: double plant vs AutoDiffXd plant.

    Why: decides which path the batch evaluators use (the double one).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    builder = DiagramBuilder()
    plant, _ = build_arm_scene(builder)
    builder.Build()
    ctx = plant.CreateDefaultContext()
    ee, world = plant.GetFrameByName(EE_FRAME), plant.world_frame()
    Q = np.random.default_rng(seed).uniform(plant.GetPositionLowerLimits(),
                                            plant.GetPositionUpperLimits(), (n, 7))
    zero = np.zeros(3)
    t0 = time.perf_counter()
    for qi in Q:
        plant.SetPositions(ctx, qi)
        X = ee.CalcPoseInWorld(ctx)
        X.rotation().matrix(), X.translation()
        plant.CalcJacobianSpatialVelocity(ctx, JacobianWrtVariable.kV, ee, zero, world, world)
    t_double = (time.perf_counter() - t0) / n * 1e6

    ad_plant = plant.ToAutoDiffXd()
    ad_ctx = ad_plant.CreateDefaultContext()
    ad_ee, ad_world = ad_plant.GetFrameByName(EE_FRAME), ad_plant.world_frame()
    t0 = time.perf_counter()
    for qi in Q:
        ad_plant.SetPositions(ad_ctx, InitializeAutoDiff(qi))
        X = ad_plant.CalcRelativeTransform(ad_ctx, ad_world, ad_ee)
        ExtractGradient(X.rotation().matrix().reshape(-1))
        ExtractGradient(X.translation())
    t_ad = (time.perf_counter() - t0) / n * 1e6
    return {"double_us_per_particle": t_double, "autodiff_us_per_particle": t_ad}
