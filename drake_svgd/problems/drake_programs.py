"""A public suite of Drake-built programs for comparing SVGD with SNOPT/IPOPT multi-start.

Every builder returns a :class:`DrakeProgram`: the ``MathematicalProgram`` exactly as Drake's
own front ends build it (``InverseKinematics``, ``DirectCollocation``,
``KinematicTrajectoryOptimization``, ``MathematicalProgram`` with norm costs and cones), a
seeded start sampler, the temperature ``alpha`` of the target ``exp(-alpha f)`` and the
tolerance under which two answers count as the same one (:func:`drake_svgd.multistart.
count_distinct`). The programs are not simplified for SVGD: they are what a Drake user
writes, which is the point of the suite.

========================  ====  ==========================================================
name                      d     what
========================  ====  ==========================================================
``ik_shelf``              7     iiwa IK into a shelf on the table: position box, orientation
                                cone, minimum distance, quadratic error cost
``ik_shelf_point``        7     the same with the position as 3 equalities (lower == upper)
``pendulum_swingup``      83    ``DirectCollocation`` pendulum swing-up (21 knots)
``cartpole_swingup``      185   ``DirectCollocation`` cart-pole swing-up with input limits
                                (Drake's cart-pole model, 31 knots)
``acrobot_obstacle``      21    ``KinematicTrajectoryOptimization`` of the acrobot around a box
``point_disc``            17    ``KinematicTrajectoryOptimization`` of a 2D point around a disc
``norms_l1_linf``         3     L1 + L-infinity norm costs in a box
``norm_l2_lorentz``       3     L2 norm cost with a Lorentz cone constraint
``hs71``                  4     Hock-Schittkowski 71 at alpha = 200
``circle_linear``         2     circle equality, linear cost (von Mises on the angle)
``plane_quadratic``       3     linear equality, quadratic cost (Gaussian in the plane)
========================  ====  ==========================================================

Starts are drawn in the program's ``decision_variables()`` order, so the same array feeds
``SnoptSolver().Solve(prog, x0)`` and ``SvgdSolver().Solve(prog, initial_guess=starts)``.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Dict, NamedTuple, Tuple

import numpy as np
from pydrake.solvers import (
    L1NormCost,
    L2NormCost,
    LInfNormCost,
    MathematicalProgram,
    QuadraticConstraint,
)

__all__ = [
    "DrakeProgram",
    "BUILDERS",
    "build",
    "build_all",
    "make_ik_shelf",
    "make_ik_shelf_point",
    "make_ik_free_wrist",
    "make_pendulum_swingup",
    "make_cartpole_swingup",
    "make_acrobot_obstacle",
    "make_point_disc",
    "make_norms_l1_linf",
    "make_norm_l2_lorentz",
    "make_hs71",
    "make_circle_linear",
    "make_plane_quadratic",
    "HS71_OPTIMUM",
    "ACROBOT_SDF",
    "CARTPOLE_SDF",
    "ACROBOT_OBSTACLE",
    "SHELF_BOXES",
    "plane_quadratic_in_plane_std",
]


class DrakeProgram(NamedTuple):
    """One program of the suite.

    Attributes
    ----------
    name : str
    prog : pydrake.solvers.MathematicalProgram
    variables : (d,) array of pydrake Variables
        ``prog.decision_variables()``: the column order of starts and solutions.
    draw_starts : callable
        ``draw_starts(n, rng) -> (n, d)`` with a ``numpy.random.Generator``.
    distinct_tolerance : float
        Two answers closer than this in the max norm (in the variables' own units) are the
        same answer (:func:`drake_svgd.multistart.count_distinct`).
    alpha : float
        Inverse temperature of the SVGD target ``exp(-alpha f)``.
    keepalive : tuple
        Objects the program's bindings alias (diagram, contexts, the trajectory
        optimisation): they must live as long as ``prog``.
    """

    name: str
    prog: MathematicalProgram
    variables: np.ndarray
    draw_starts: Callable[[int, np.random.Generator], np.ndarray]
    distinct_tolerance: float
    alpha: float
    keepalive: Tuple[Any, ...] = ()

    @property
    def num_vars(self) -> int:
        return int(self.prog.num_vars())


def _uniform_in_bounds(lower: np.ndarray, upper: np.ndarray):
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)

    def draw(n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(lower, upper, size=(n, lower.size))

    return draw


def _columns(prog: MathematicalProgram, variables) -> np.ndarray:
    return np.asarray(prog.FindDecisionVariableIndices(np.asarray(variables).ravel()), int)


def _control_points_and_duration(prog: MathematicalProgram, trajopt, bound: float,
                                 duration: Tuple[float, float]):
    """A KinematicTrajectoryOptimization's initial draw: control points uniform in
    ``[-bound, bound]``, the duration uniform in ``duration`` (those are all its variables)."""
    cp_cols = _columns(prog, trajopt.control_points())
    t_cols = _columns(prog, [trajopt.duration()])
    size = prog.num_vars()

    def draw(n: int, rng: np.random.Generator) -> np.ndarray:
        Z = np.empty((n, size))
        Z[:, cp_cols] = rng.uniform(-bound, bound, size=(n, cp_cols.size))
        Z[:, t_cols] = rng.uniform(*duration, size=(n, 1))
        return Z

    return draw


# ----------------------------------------------------------------------------------------
# a. iiwa IK into a shelf
# ----------------------------------------------------------------------------------------
#: Shelf boxes welded to the world, (name, centre xyz, size xyz) [m]. The shelf stands on the
#: table (top at z = 0.20): a back wall at x = 0.96, two side walls at y = ±0.35, a board at
#: z = 0.55 and a top at z = 0.90, so each compartment is about 0.33 m high and 0.68 m wide,
#: open towards the robot (-x).
SHELF_BOXES = (
    ("shelf_back", (0.96, 0.0, 0.55), (0.02, 0.72, 0.70)),
    ("shelf_left", (0.78, 0.35, 0.55), (0.36, 0.02, 0.70)),
    ("shelf_right", (0.78, -0.35, 0.55), (0.36, 0.02, 0.70)),
    ("shelf_board", (0.78, 0.0, 0.55), (0.36, 0.72, 0.02)),
    ("shelf_top", (0.78, 0.0, 0.90), (0.36, 0.72, 0.02)),
)
#: End-effector target in the shelf's upper compartment (z in [0.56, 0.89]); the hand's
#: orientation is R_WE = RotY(pi/2), i.e. approach axis +z_E along world +x (into the shelf).
_SHELF_TARGET = (0.62, 0.0, 0.72)
_IK_NOMINAL = (0.0, 0.6, 0.0, -1.2, 0.0, 0.9, 0.0)


def _shelf_scene():
    """iiwa + table + shelf boxes in one diagram; (diagram, context, plant, plant_context)."""
    from pydrake.geometry import Box
    from pydrake.math import RigidTransform
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, CoulombFriction
    from pydrake.systems.framework import DiagramBuilder

    from .arm_ik import DEFAULT_TABLE_HEIGHT, IIWA_URDF, TABLE_CENTER_X, TABLE_SDF

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.0)
    parser = Parser(plant)
    parser.AddModels(IIWA_URDF)
    parser.AddModels(TABLE_SDF)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("table_top"),
                     RigidTransform([TABLE_CENTER_X, 0.0, DEFAULT_TABLE_HEIGHT]))
    for name, centre, size in SHELF_BOXES:
        plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform(list(centre)),
                                        Box(*size), name, CoulombFriction(0.5, 0.5))
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    return diagram, context, plant, plant.GetMyMutableContextFromRoot(context)


def make_ik_shelf(position_half_width: float = 0.05, point: bool = False,
                  orientation: bool = True) -> DrakeProgram:
    """``InverseKinematics`` of the iiwa reaching into a shelf on the table.

    Constraints: end-effector origin in a ±``position_half_width`` box around
    ``_SHELF_TARGET`` (``point=True``: exactly at it, 3 equalities), hand rotation within
    0.25 rad of ``R_WE = RotY(pi/2)`` (approach axis +z_E into the shelf along world +x;
    ``AddOrientationConstraint``), every unfiltered geometry pair at
    least 0.01 m apart (``AddMinimumDistanceLowerBoundConstraint(0.01, 0.05)``: arm-table,
    arm-shelf and arm self pairs), joint limits (bounding box). Cost: ``|q - q_nominal|²``
    (``AddQuadraticErrorCost``). Starts: uniform in the joint limits. ``orientation=False``
    leaves the orientation constraint out (:func:`make_ik_free_wrist`).
    """
    from pydrake.math import RollPitchYaw, RotationMatrix
    from pydrake.multibody.inverse_kinematics import InverseKinematics

    from .arm_ik import EE_FRAME

    diagram, context, plant, plant_context = _shelf_scene()
    ik = InverseKinematics(plant, plant_context, with_joint_limits=True)
    ee = plant.GetFrameByName(EE_FRAME)
    target = np.asarray(_SHELF_TARGET)
    half = 0.0 if point else float(position_half_width)
    ik.AddPositionConstraint(ee, np.zeros(3), plant.world_frame(), target - half, target + half)
    # R_WE with +z_E along world +x: a rotation of +pi/2 about world y.
    R_WE = RotationMatrix(RollPitchYaw(0.0, math.pi / 2, 0.0))
    if orientation:
        ik.AddOrientationConstraint(plant.world_frame(), R_WE, ee, RotationMatrix(), 0.25)
    ik.AddMinimumDistanceLowerBoundConstraint(0.01, 0.05)
    q = ik.q()
    prog = ik.get_mutable_prog()
    prog.AddQuadraticErrorCost(np.eye(7), np.asarray(_IK_NOMINAL), q)
    lower, upper = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    cols = _columns(prog, q)
    if not np.array_equal(cols, np.arange(7)):
        raise RuntimeError("InverseKinematics' q is expected to be the program's variables")
    name = "ik_shelf_point" if point else "ik_shelf" if orientation else "ik_free_wrist"
    return DrakeProgram(name, prog,
                        prog.decision_variables(), _uniform_in_bounds(lower, upper),
                        distinct_tolerance=0.1, alpha=1.0,
                        keepalive=(ik, diagram, context, plant, plant_context))


def make_ik_free_wrist() -> DrakeProgram:
    """:func:`make_ik_shelf` without the orientation constraint: the hand's origin and the
    link-7 sphere lie on joint 7's axis, so no constraint sees q7 and its marginal is the
    cost's own, N(0, 1 / (2 alpha)) (the joint limits cut 1e-5 of it): a known answer inside
    a real IK program."""
    return make_ik_shelf(orientation=False)


def make_ik_shelf_point() -> DrakeProgram:
    """:func:`make_ik_shelf` with the position as three equalities (lower == upper)."""
    return make_ik_shelf(point=True)


# ----------------------------------------------------------------------------------------
# b. DirectCollocation pendulum swing-up
# ----------------------------------------------------------------------------------------
def make_pendulum_swingup(num_knots: int = 21, torque_limit: float = 3.0) -> DrakeProgram:
    """Drake's pendulum swing-up by ``DirectCollocation`` (the set-up of Drake's pendulum
    trajectory-optimisation example).

    ``PendulumPlant``, ``num_knots`` knots with time steps in [0.2, 0.5] s, equal intervals,
    ``|u| <= torque_limit`` at every knot, state (0, 0) -> (pi, 0), running cost ``10 u²``.
    Variables: ``num_knots - 1`` steps h, ``2 num_knots`` states, ``num_knots`` inputs (83
    for 21 knots). Starts: h uniform in its bounds, the angle on the straight line from 0 to
    pi plus N(0, 0.5²) noise, the rate N(0, 1), u uniform in the torque limits.
    """
    from pydrake.examples import PendulumPlant
    from pydrake.planning import DirectCollocation

    plant = PendulumPlant()
    context = plant.CreateDefaultContext()
    dircol = DirectCollocation(plant, context, num_time_samples=num_knots,
                               minimum_time_step=0.2, maximum_time_step=0.5,
                               input_port_index=plant.get_input_port().get_index())
    prog = dircol.prog()
    dircol.AddEqualTimeIntervalsConstraints()
    u = dircol.input()
    dircol.AddConstraintToAllKnotPoints(-torque_limit <= u[0])
    dircol.AddConstraintToAllKnotPoints(u[0] <= torque_limit)
    x0, xf = np.array([0.0, 0.0]), np.array([math.pi, 0.0])
    prog.AddBoundingBoxConstraint(x0, x0, dircol.initial_state())
    prog.AddBoundingBoxConstraint(xf, xf, dircol.final_state())
    dircol.AddRunningCost(10.0 * u[0] ** 2)
    return _pendulum_program(prog, dircol, plant, context, num_knots, torque_limit)


def _pendulum_program(prog, dircol, plant, context, num_knots, torque_limit) -> DrakeProgram:
    variables = prog.decision_variables()
    d = variables.size
    h_cols, x_cols, u_cols = _knot_columns(prog, dircol, num_knots, 2)
    theta, rate = x_cols[:, 0], x_cols[:, 1]

    def draw(n: int, rng: np.random.Generator) -> np.ndarray:
        Z = np.empty((n, d))
        Z[:, h_cols] = rng.uniform(0.2, 0.5, size=(n, h_cols.size))
        Z[:, theta] = np.linspace(0.0, math.pi, num_knots) + rng.normal(0.0, 0.5,
                                                                       (n, num_knots))
        Z[:, rate] = rng.normal(0.0, 1.0, size=(n, num_knots))
        Z[:, u_cols] = rng.uniform(-torque_limit, torque_limit, size=(n, num_knots))
        return Z

    return DrakeProgram("pendulum_swingup", prog, variables, draw, distinct_tolerance=0.1,
                        alpha=1.0, keepalive=(dircol, plant, context))


# ----------------------------------------------------------------------------------------
# b'. DirectCollocation cart-pole swing-up
# ----------------------------------------------------------------------------------------
#: Drake's cart-pole (share/drake/examples/multibody/cart_pole/cart_pole.sdf): a 10 kg cart
#: on a prismatic joint along x (actuated), a 1 kg point mass 0.5 m down a pole on an
#: unactuated pin; state (x, theta, xdot, thetadot), theta = 0 hanging down.
CARTPOLE_SDF = "package://drake/examples/multibody/cart_pole/cart_pole.sdf"


def make_cartpole_swingup(num_knots: int = 31, force_limit: float = 50.0,
                          time_step: Tuple[float, float] = (0.05, 0.2)) -> DrakeProgram:
    """``DirectCollocation`` swing-up of Drake's cart-pole with input limits.

    ``MultibodyPlant`` from :data:`CARTPOLE_SDF` (continuous time), ``num_knots`` knots
    with equal time steps in ``time_step``, ``|u| <= force_limit`` on the cart at every
    knot, state (0, 0, 0, 0) -> (0, pi, 0, 0) (the pole from hanging to upright, the cart
    back where it started), running cost ``u²``. Variables: ``num_knots - 1`` steps h,
    ``4 num_knots`` states, ``num_knots`` inputs (185 for 31 knots). SNOPT from the starts
    below ends in several local optima (pumping once or twice, either way round). Starts:
    h uniform in its bounds, the cart position N(0, 0.5²), the pole angle on the straight
    line from 0 to pi plus N(0, 0.5²) noise, both rates N(0, 1), u uniform in a fifth of
    the force limit.
    """
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant
    from pydrake.planning import DirectCollocation

    plant = MultibodyPlant(time_step=0.0)
    Parser(plant).AddModelsFromUrl(CARTPOLE_SDF)
    plant.Finalize()
    context = plant.CreateDefaultContext()
    h_min, h_max = time_step
    dircol = DirectCollocation(plant, context, num_time_samples=num_knots,
                               minimum_time_step=h_min, maximum_time_step=h_max,
                               input_port_index=plant.get_actuation_input_port().get_index())
    prog = dircol.prog()
    dircol.AddEqualTimeIntervalsConstraints()
    u = dircol.input()
    dircol.AddConstraintToAllKnotPoints(-force_limit <= u[0])
    dircol.AddConstraintToAllKnotPoints(u[0] <= force_limit)
    x0, xf = np.zeros(4), np.array([0.0, math.pi, 0.0, 0.0])
    prog.AddBoundingBoxConstraint(x0, x0, dircol.initial_state())
    prog.AddBoundingBoxConstraint(xf, xf, dircol.final_state())
    dircol.AddRunningCost(u[0] ** 2)
    h_cols, x_cols, u_cols = _knot_columns(prog, dircol, num_knots, 4)
    d = prog.num_vars()

    def draw(n: int, rng: np.random.Generator) -> np.ndarray:
        Z = np.empty((n, d))
        Z[:, h_cols] = rng.uniform(h_min, h_max, size=(n, h_cols.size))
        Z[:, x_cols[:, 0]] = rng.normal(0.0, 0.5, size=(n, num_knots))
        Z[:, x_cols[:, 1]] = np.linspace(0.0, math.pi, num_knots) + rng.normal(
            0.0, 0.5, (n, num_knots))
        Z[:, x_cols[:, 2:]] = rng.normal(0.0, 1.0, size=(n, num_knots, 2))
        Z[:, u_cols] = rng.uniform(-0.2 * force_limit, 0.2 * force_limit,
                                   size=(n, num_knots))
        return Z

    return DrakeProgram("cartpole_swingup", prog, prog.decision_variables(), draw,
                        distinct_tolerance=0.1, alpha=1.0, keepalive=(dircol, plant, context))


def _knot_columns(prog, dircol, num_knots: int, num_states: int):
    """Columns of a DirectCollocation's steps h (num_knots - 1,), states (num_knots,
    num_states) and inputs (num_knots,): its variables named h(.), x(.), u(.), the states
    knot-major, checked against its initial_state()/final_state() placeholders' indices."""
    names = [v.get_name() for v in prog.decision_variables()]
    h_cols = _columns(prog, [dircol.time_step(k)[0] for k in range(num_knots - 1)])
    x_cols = np.array([i for i, nm in enumerate(names) if nm.startswith("x(")])
    u_cols = np.array([i for i, nm in enumerate(names) if nm.startswith("u(")])
    if x_cols.size == num_states * num_knots:
        x_cols = x_cols.reshape(num_knots, num_states)
    if (x_cols.shape != (num_knots, num_states) or u_cols.size != num_knots
            or not np.array_equal(x_cols[0], _columns(prog, dircol.initial_state()))
            or not np.array_equal(x_cols[-1], _columns(prog, dircol.final_state()))):
        raise RuntimeError("DirectCollocation's state variables are not laid out knot-major "
                           "as expected; the start sampler needs updating")
    return h_cols, x_cols, u_cols


# ----------------------------------------------------------------------------------------
# c. KinematicTrajectoryOptimization of the acrobot around a box
# ----------------------------------------------------------------------------------------
#: The acrobot model shipped with pydrake (share/drake/examples/acrobot/Acrobot.sdf): links
#: of 1 m and 2 m swinging in the x-z plane about the y axis, collision cylinders r = 0.05.
ACROBOT_SDF = "package://drake/examples/acrobot/Acrobot.sdf"
#: Box obstacle (centre, size) [m] in the swing's way: a positive shoulder angle swings the
#: arm towards -x, and the straight arm at 53 degrees (the box's direction, 2 m out) would
#: pass through it, so the elbow must fold one way or the other to go round it. The box
#: spans y in [-0.3, 0.7], covering both links (y = 0.15 and 0.25).
ACROBOT_OBSTACLE = ((-1.6, 0.2, -1.2), (0.4, 1.0, 0.4))


def make_acrobot_obstacle(num_control_points: int = 10, num_samples: int = 10,
                          minimum_distance: float = 0.01) -> DrakeProgram:
    """``KinematicTrajectoryOptimization`` of the acrobot from hanging (0, 0) to upright
    (pi, 0) with a box obstacle.

    Order-4 B-spline with ``num_control_points`` control points (2 each) and a duration.
    Constraints: start and goal positions and zero velocities at s = 0 and 1, positions in
    [-2 pi, 2 pi], velocities in [-4, 4] rad/s, duration in [0.5, 5] s, and
    ``MinimumDistanceLowerBoundConstraint(plant, minimum_distance, ...)`` (influence offset
    0.05) at ``num_samples`` s in (0, 1) via ``AddPathPositionConstraint(constraint, s)``.
    Costs: ``AddDurationCost(1)`` and ``AddPathLengthCost(1)``. Starts: control points
    uniform in the position bounds, duration uniform in its bounds.
    """
    from pydrake.geometry import Box
    from pydrake.math import RigidTransform
    from pydrake.multibody.inverse_kinematics import MinimumDistanceLowerBoundConstraint
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, CoulombFriction
    from pydrake.planning import KinematicTrajectoryOptimization
    from pydrake.systems.framework import DiagramBuilder

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.0)
    Parser(plant).AddModelsFromUrl(ACROBOT_SDF)
    centre, size = ACROBOT_OBSTACLE
    plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform(list(centre)), Box(*size),
                                    "obstacle", CoulombFriction(0.5, 0.5))
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)

    nq = plant.num_positions()
    trajopt = KinematicTrajectoryOptimization(nq, num_control_points, spline_order=4,
                                              duration=2.0)
    prog = trajopt.get_mutable_prog()
    q0, qf = np.zeros(nq), np.array([math.pi, 0.0])
    q_lim, v_lim, duration = 2.0 * math.pi, 4.0, (0.5, 5.0)
    trajopt.AddDurationCost(1.0)
    trajopt.AddPathLengthCost(1.0)
    trajopt.AddPositionBounds(-q_lim * np.ones(nq), q_lim * np.ones(nq))
    trajopt.AddVelocityBounds(-v_lim * np.ones(nq), v_lim * np.ones(nq))
    trajopt.AddDurationConstraint(*duration)
    trajopt.AddPathPositionConstraint(q0, q0, 0.0)
    trajopt.AddPathPositionConstraint(qf, qf, 1.0)
    trajopt.AddPathVelocityConstraint(np.zeros(nq), np.zeros(nq), 0.0)
    trajopt.AddPathVelocityConstraint(np.zeros(nq), np.zeros(nq), 1.0)
    clearance = MinimumDistanceLowerBoundConstraint(plant, minimum_distance, plant_context,
                                                    None, 0.05)
    for s in np.linspace(0.0, 1.0, num_samples + 2)[1:-1]:
        trajopt.AddPathPositionConstraint(clearance, float(s))
    variables = prog.decision_variables()
    draw = _control_points_and_duration(prog, trajopt, q_lim, duration)

    return DrakeProgram("acrobot_obstacle", prog, variables, draw, distinct_tolerance=0.2,
                        alpha=1.0, keepalive=(trajopt, clearance, diagram, context, plant,
                                              plant_context))


# ----------------------------------------------------------------------------------------
# d. KinematicTrajectoryOptimization of a 2D point around a disc
# ----------------------------------------------------------------------------------------
def make_point_disc(num_control_points: int = 8, num_samples: int = 9,
                    radius: float = 0.5) -> DrakeProgram:
    """``KinematicTrajectoryOptimization`` of a free 2D point from (-1, 0) to (1, 0) around a
    disc of ``radius`` at the origin.

    The disc constraint ``|r(s)|² >= radius²`` at ``num_samples`` s in (0, 1) is a quadratic
    constraint on the control points: ``r(s) = Σ_i B_i(s) P_i`` with the B-spline basis of
    the trajectory (``trajopt.basis().EvaluateBasisFunctionI``). Positions in [-2, 2]²,
    zero velocity at both ends, duration in [0.5, 3]; costs ``AddDurationCost(1)`` and
    ``AddPathLengthCost(1)``. Two modes: over and under the disc. Starts: control points
    uniform in the position bounds, duration uniform in its bounds.
    """
    from pydrake.planning import KinematicTrajectoryOptimization

    trajopt = KinematicTrajectoryOptimization(2, num_control_points, spline_order=4,
                                              duration=1.0)
    prog = trajopt.get_mutable_prog()
    start, goal = np.array([-1.0, 0.0]), np.array([1.0, 0.0])
    bound, duration = 2.0, (0.5, 3.0)
    trajopt.AddDurationCost(1.0)
    trajopt.AddPathLengthCost(1.0)
    trajopt.AddPositionBounds(-bound * np.ones(2), bound * np.ones(2))
    trajopt.AddDurationConstraint(*duration)
    trajopt.AddPathPositionConstraint(start, start, 0.0)
    trajopt.AddPathPositionConstraint(goal, goal, 1.0)
    trajopt.AddPathVelocityConstraint(np.zeros(2), np.zeros(2), 0.0)
    trajopt.AddPathVelocityConstraint(np.zeros(2), np.zeros(2), 1.0)
    basis = trajopt.basis()
    P = trajopt.control_points()  # (2, num_control_points) Variables
    z = np.concatenate([P[0], P[1]])
    for s in np.linspace(0.0, 1.0, num_samples + 2)[1:-1]:
        b = np.array([basis.EvaluateBasisFunctionI(i, float(s))
                      for i in range(num_control_points)])
        # |r(s)|² = (b·P_x)² + (b·P_y)² = ½ zᵀ Q z with Q = 2 blockdiag(b bᵀ, b bᵀ): PSD, and
        # a lower bound on it makes the constraint nonconvex (outside the disc).
        Q = 2.0 * np.kron(np.eye(2), np.outer(b, b))
        prog.AddQuadraticConstraint(Q, np.zeros(z.size), radius ** 2, np.inf, z,
                                    hessian_type=QuadraticConstraint.HessianType
                                    .kPositiveSemidefinite)
    variables = prog.decision_variables()
    draw = _control_points_and_duration(prog, trajopt, bound, duration)

    return DrakeProgram("point_disc", prog, variables, draw, distinct_tolerance=0.1,
                        alpha=1.0, keepalive=(trajopt,))


# ----------------------------------------------------------------------------------------
# e. norm costs
# ----------------------------------------------------------------------------------------
def make_norms_l1_linf(alpha: float = 2.0) -> DrakeProgram:
    """``|x - a|_1 + |x - b|_inf`` on x in [-2, 2]³, a = (1, 0, 0), b = (-1, 0.5, 0).

    ``L1NormCost`` and ``LInfNormCost`` bindings (pydrake has no ``AddL1NormCost`` method:
    ``prog.AddCost(L1NormCost(A, b), x)``). The cost is piecewise linear with kinks where
    a residual is zero; its minimisers form a segment between a and b's region. Starts:
    uniform in the box.
    """
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    a, b = np.array([1.0, 0.0, 0.0]), np.array([-1.0, 0.5, 0.0])
    prog.AddCost(L1NormCost(np.eye(3), -a), x)
    prog.AddCost(LInfNormCost(np.eye(3), -b), x)
    prog.AddBoundingBoxConstraint(-2.0, 2.0, x)
    return DrakeProgram("norms_l1_linf", prog, prog.decision_variables(),
                        _uniform_in_bounds(-2.0 * np.ones(3), 2.0 * np.ones(3)),
                        distinct_tolerance=0.05, alpha=alpha)


def make_norm_l2_lorentz(alpha: float = 2.0) -> DrakeProgram:
    """``|x - c|_2`` with ``x_0 >= sqrt(x_1² + x_2²)`` (``AddLorentzConeConstraint``), x in
    [-2, 2]³, c = (0, 1.5, 0) outside the cone, so the minimiser (0.75, 0.75, 0) is on the
    cone's surface. ``prog.AddCost(L2NormCost(I, -c), x)``. Starts: uniform in the box.
    """
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    c = np.array([0.0, 1.5, 0.0])
    prog.AddCost(L2NormCost(np.eye(3), -c), x)
    prog.AddLorentzConeConstraint(np.eye(3), np.zeros(3), x)
    prog.AddBoundingBoxConstraint(-2.0, 2.0, x)
    return DrakeProgram("norm_l2_lorentz", prog, prog.decision_variables(),
                        _uniform_in_bounds(-2.0 * np.ones(3), 2.0 * np.ones(3)),
                        distinct_tolerance=0.05, alpha=alpha)


# ----------------------------------------------------------------------------------------
# f. Hock-Schittkowski 71
# ----------------------------------------------------------------------------------------
#: Optimal value of HS71 (Hock & Schittkowski 1981, problem 71), at
#: x* = (1, 4.7429994, 3.8211503, 1.3794082).
HS71_OPTIMUM = 17.0140173


def make_hs71(alpha: float = 200.0) -> DrakeProgram:
    """Hock-Schittkowski 71: ``f = x1 x4 (x1 + x2 + x3) + x3``, ``x1 x2 x3 x4 >= 25``,
    ``Σ x_i² = 40``, ``1 <= x_i <= 5``; optimum :data:`HS71_OPTIMUM`.

    A nonconvex polynomial NLP whose cost decreases without bound outside its box (e.g.
    x1 -> -inf with x4 > 0), so a method that leaves the box before it is pulled back
    diverges. At alpha = 200 the target concentrates near the optimum. Starts: uniform in
    the box.
    """
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(4, "x")
    prog.AddCost(x[0] * x[3] * (x[0] + x[1] + x[2]) + x[2])
    prog.AddConstraint(x[0] * x[1] * x[2] * x[3] >= 25.0)
    prog.AddConstraint(x[0] ** 2 + x[1] ** 2 + x[2] ** 2 + x[3] ** 2 == 40.0)
    prog.AddBoundingBoxConstraint(1.0, 5.0, x)
    return DrakeProgram("hs71", prog, prog.decision_variables(),
                        _uniform_in_bounds(np.ones(4), 5.0 * np.ones(4)),
                        distinct_tolerance=0.05, alpha=alpha)


# ----------------------------------------------------------------------------------------
# g. circle equality with a linear cost; linear equality with a quadratic cost
# ----------------------------------------------------------------------------------------
def make_circle_linear(alpha: float = 1.0) -> DrakeProgram:
    """``x1² + x2² = 1`` with cost ``x1`` in [-2, 2]².

    On the circle x = (cos t, sin t) the target ``exp(-alpha x1)`` is a von Mises density
    of t with mean pi and concentration alpha (the arc-length measure is uniform in t).
    SNOPT finds the single minimiser (-1, 0). Starts: uniform in the box.
    """
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(2, "x")
    prog.AddLinearCost(np.array([1.0, 0.0]), 0.0, x)
    prog.AddConstraint(x[0] ** 2 + x[1] ** 2 == 1.0)
    prog.AddBoundingBoxConstraint(-2.0, 2.0, x)
    return DrakeProgram("circle_linear", prog, prog.decision_variables(),
                        _uniform_in_bounds(-2.0 * np.ones(2), 2.0 * np.ones(2)),
                        distinct_tolerance=0.05, alpha=alpha)


def plane_quadratic_in_plane_std(alpha: float) -> float:
    """Exact standard deviation along any direction in the plane of :func:`make_plane_quadratic`.

    The cost is ``|x|²``, so ``exp(-alpha |x|²)`` restricted to the plane ``a·x = b`` is an
    isotropic Gaussian in the plane's 2 coordinates with mean ``b a / |a|²`` (the plane's
    point nearest the origin) and variance ``1 / (2 alpha)`` per in-plane direction:
    std ``= 1 / sqrt(2 alpha)`` (the box [-3, 3]³ cuts it off more than 7 std away at
    alpha = 4, a negligible truncation).
    """
    return 1.0 / math.sqrt(2.0 * alpha)


def make_plane_quadratic(alpha: float = 4.0) -> DrakeProgram:
    """``x1 + x2 + x3 = 1`` with cost ``|x|²`` in [-3, 3]³; see
    :func:`plane_quadratic_in_plane_std` for the exact target. SNOPT finds the single
    minimiser (1/3, 1/3, 1/3). Starts: uniform in the box.
    """
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(3, "x")
    prog.AddQuadraticCost(2.0 * np.eye(3), np.zeros(3), x, is_convex=True)
    prog.AddLinearEqualityConstraint(np.ones((1, 3)), np.ones(1), x)
    prog.AddBoundingBoxConstraint(-3.0, 3.0, x)
    return DrakeProgram("plane_quadratic", prog, prog.decision_variables(),
                        _uniform_in_bounds(-3.0 * np.ones(3), 3.0 * np.ones(3)),
                        distinct_tolerance=0.05, alpha=alpha)


#: Builders by program name, in the suite's order.
BUILDERS: Dict[str, Callable[[], DrakeProgram]] = {
    "ik_shelf": make_ik_shelf,
    "ik_shelf_point": make_ik_shelf_point,
    "pendulum_swingup": make_pendulum_swingup,
    "cartpole_swingup": make_cartpole_swingup,
    "acrobot_obstacle": make_acrobot_obstacle,
    "point_disc": make_point_disc,
    "norms_l1_linf": make_norms_l1_linf,
    "norm_l2_lorentz": make_norm_l2_lorentz,
    "hs71": make_hs71,
    "circle_linear": make_circle_linear,
    "plane_quadratic": make_plane_quadratic,
}


def build(name: str) -> DrakeProgram:
    """The program called ``name`` (one of :data:`BUILDERS`)."""
    if name not in BUILDERS:
        raise ValueError(f"unknown program {name!r}; known: {list(BUILDERS)}")
    return BUILDERS[name]()


def build_all() -> Dict[str, DrakeProgram]:
    """Every program of the suite, by name."""
    return {name: make() for name, make in BUILDERS.items()}
