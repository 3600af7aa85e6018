"""Pictures of a particle set: a pair plot (matplotlib) for any program, and for a
MultibodyPlant program the robot's configurations ghosted in Meshcat, or for a trajectory
program the paths a frame of the robot (its end effector) follows.

* :func:`pair_plot`: histograms on the diagonal, scatter plots below it, the particles
  coloured by cost and the infeasible ones marked; a few variables by default.
* :func:`show_configurations_in_meshcat`: every configuration drawn from the plant's
  illustration geometry (SceneGraph's shapes and colours) at the bodies' poses, each
  configuration translucent so several overlap readably; geometry that is in the same place
  in every configuration (the world-welded scene, the robot's base) is drawn once, opaque.
  It sets the objects in Meshcat directly, so any finalized plant registered with a
  SceneGraph works without rebuilding its diagram. A body without illustration geometry
  (a collision-only obstacle) is drawn from its proximity geometry, grey.
* :func:`show_particles_in_meshcat`: the same for an :class:`~drake_svgd.result.SvgdResult`:
  the best particle and the ones farthest from each other.
* :func:`show_paths_in_meshcat`: for trajectories given as joint configurations along each
  one, the world path of a plant frame's origin (or of a point fixed in it) as one coloured
  polyline per trajectory (``Meshcat.SetLine``), over the world-welded scene, optionally
  with the robot ghosted at one path's end.
* :func:`show_particle_paths_in_meshcat`: the same for a result, through a function from the
  particles to their configurations (:func:`kinematic_trajectory_configurations` for a
  ``KinematicTrajectoryOptimization``).
* :func:`export_meshcat_html`: Meshcat's scene as one self-contained HTML page
  (``Meshcat.StaticHtml``), viewable offline.
"""
from __future__ import annotations

import os
import re
from typing import TYPE_CHECKING, Any, Callable, List, NamedTuple, Optional, Union

import numpy as np

from .inference_data import variable_groups, variable_names

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from .result import SvgdResult

__all__ = ["DEFAULT_PLOT_VARIABLES", "plot_columns", "pair_plot",
           "show_configurations_in_meshcat", "show_particles_in_meshcat",
           "show_paths_in_meshcat", "show_particle_paths_in_meshcat",
           "kinematic_trajectory_configurations", "export_meshcat_html", "PATH_COLOURS"]

#: How many variables :func:`pair_plot` shows when none are named (the first ones).
DEFAULT_PLOT_VARIABLES = 4
#: How many configurations :func:`show_particles_in_meshcat` draws by default.
DEFAULT_SHOWN = 8


# ------------------------------------------------------------------------------ pair plot
def plot_columns(result: "SvgdResult", variables: Any = None,
                 max_variables: int = DEFAULT_PLOT_VARIABLES) -> np.ndarray:
    """The particles' columns for ``variables``: pydrake Variables (one or an array), names
    (``"q(2)"``, or an array's name ``"q"`` for all its elements), or a list mixing them;
    None gives the first ``max_variables`` columns."""
    names = variable_names(result)
    if variables is None:
        if not (isinstance(max_variables, (int, np.integer)) and max_variables >= 1):
            raise ValueError(f"`max_variables` must be an int >= 1, got {max_variables!r}")
        return np.arange(min(len(names), int(max_variables)))
    items = (list(np.asarray(variables, dtype=object).ravel())
             if not isinstance(variables, str) else [variables])
    if not items:
        raise ValueError("`variables` is empty; name at least one variable of the program")
    by_name = {group.name: group.columns for group in variable_groups(names)}
    for column, name in enumerate(names):
        by_name.setdefault(name, np.array([column]))
    columns: List[int] = []
    for item in items:
        if isinstance(item, str):
            if item not in by_name:
                known = ", ".join(list(by_name)[:12])
                raise ValueError(f"`variables`: {item!r} is not a variable of the program "
                                 f"(its variables: {known}{', ...' if len(by_name) > 12 else ''})")
            columns += [int(c) for c in by_name[item]]
        elif hasattr(item, "get_id"):
            columns.append(_variable_column(result, item, "variables"))
        else:
            raise TypeError("`variables` must hold pydrake Variables or variable names, got "
                            f"{type(item).__name__}")
    return np.array(columns, dtype=int)


def _variable_column(result: "SvgdResult", variable, argument: str) -> int:
    """The particle column of one pydrake Variable (by id, or by name for a loaded result:
    ``SvgdResult._columns``), or a ValueError naming it and ``argument``."""
    try:
        return int(result._columns([variable])[1][0])
    except ValueError:
        raise ValueError(f"`{argument}`: {variable.get_name()!r} is not a decision variable "
                         "of the solved program") from None


def pair_plot(result: "SvgdResult", variables: Any = None, *,
              max_variables: int = DEFAULT_PLOT_VARIABLES, path: Optional[str] = None,
              size: float = 2.0) -> "Figure":
    """The particles' pair plot: k×k panels for k variables, histograms on the diagonal and
    scatter plots below it (the k (k + 1) / 2 axes of the figure), colour = cost, an
    infeasible particle marked by a red cross.

    ``variables`` as in :func:`plot_columns`; ``path`` writes a PNG there; ``size`` is a
    panel's side in inches. A matplotlib ``Figure`` is returned, not registered with pyplot
    (nothing is left open however many plots are made).
    """
    from matplotlib.figure import Figure

    columns = plot_columns(result, variables, max_variables)
    names = variable_names(result)
    X = result.particles[:, columns]
    k = len(columns)
    feasible = result.feasible
    fig = Figure(figsize=(size * k + 0.5, size * k + 0.5), layout="constrained")
    axes = fig.subplots(k, k, squeeze=False)
    bins = int(np.clip(np.sqrt(X.shape[0]) * 1.5, 5, 40))
    for i in range(k):
        for j in range(k):
            ax = axes[i, j]
            if j > i:
                ax.remove()
                continue
            if i == j:
                ax.hist(X[:, i], bins=bins, color="C0", alpha=0.8)
                ax.set_yticks([])
            else:
                ax.scatter(X[feasible, j], X[feasible, i], c=result.costs[feasible], s=10,
                           cmap="viridis")
                if (~feasible).any():
                    ax.scatter(X[~feasible, j], X[~feasible, i], marker="x", color="red",
                               s=20)
            if i == k - 1:
                ax.set_xlabel(names[columns[j]])
            if j == 0 and i > 0:
                ax.set_ylabel(names[columns[i]])
    fig.suptitle(f"{X.shape[0]} particles ({result.status.value}); colour: cost")
    if path is not None:
        fig.savefig(os.fspath(path), dpi=100)
    return fig


# ---------------------------------------------------------------------------------- Meshcat
def _check_plant(plant, scene_graph) -> None:
    from pydrake.geometry import SceneGraph
    from pydrake.multibody.plant import MultibodyPlant

    if not isinstance(plant, MultibodyPlant):
        raise TypeError(f"`plant` must be a pydrake MultibodyPlant, got {type(plant).__name__}")
    if not isinstance(scene_graph, SceneGraph):
        raise TypeError("`scene_graph` must be the pydrake SceneGraph the plant is registered "
                        f"with, got {type(scene_graph).__name__}")
    if not plant.is_finalized():
        raise ValueError("`plant` must be finalized (plant.Finalize()) before its "
                         "configurations can be drawn")
    source = plant.get_source_id()
    if source is None or not scene_graph.model_inspector().SourceIsRegistered(source):
        raise ValueError("`plant` has no geometry registered with this `scene_graph` (build "
                         "them together, e.g. AddMultibodyPlantSceneGraph)")


class _Geometry(NamedTuple):
    """One illustration geometry: its Meshcat name, shape, colour, body and pose in it."""

    name: str
    shape: Any
    rgba: Any
    body: Any
    X_BG: Any


def _path_part(name: str) -> str:
    """``name`` as one element of a Meshcat path (no ``/``, no spaces)."""
    return re.sub(r"[^\w.-]", "_", name)


def _drawn_geometry(plant, scene_graph) -> List[_Geometry]:
    """The plant's illustration geometry, in body order; a body without any is drawn from its
    proximity geometry, grey (a collision-only obstacle welded to the world, or a plant
    without visuals)."""
    from pydrake.geometry import Role
    from pydrake.multibody.tree import BodyIndex

    out: List[_Geometry] = []
    for b in range(plant.num_bodies()):
        body = plant.get_body(BodyIndex(b))
        out += (_body_geometry(plant, scene_graph, body, Role.kIllustration)
                or _body_geometry(plant, scene_graph, body, Role.kProximity))
    if not out:
        raise ValueError("`plant` has no illustration or proximity geometry to draw")
    return out


def _body_geometry(plant, scene_graph, body, role) -> List[_Geometry]:
    from pydrake.geometry import Rgba, Role

    inspector = scene_graph.model_inspector()
    default = Rgba(0.9, 0.9, 0.9, 1.0)
    frame = plant.GetBodyFrameIdIfExists(body.index())
    if frame is None:
        return []
    owner = _path_part(plant.GetModelInstanceName(body.model_instance()))
    out = []
    for g, geometry in enumerate(inspector.GetGeometries(frame, role)):
        properties = (inspector.GetIllustrationProperties(geometry)
                      if role == Role.kIllustration else None)
        rgba = (properties.GetPropertyOrDefault("phong", "diffuse", default)
                if properties is not None else default)
        name = f"{owner}/{_path_part(body.name())}/{g}"
        out.append(_Geometry(name, inspector.GetShape(geometry), rgba, body,
                             inspector.GetPoseInFrame(geometry)))
    return out


#: Where the camera looks from (world frame, toward the drawing's centre): from -y, a little
#: from +x and above, so a robot reaching along +x is seen side-on.
_VIEW_DIRECTION = np.array([0.35, -1.0, 0.55]) / np.linalg.norm([0.35, -1.0, 0.55])


def _frame_camera(meshcat, points: np.ndarray) -> None:
    """Look at the bounding box of ``points`` (the configurations' geometry origins) from
    ``_VIEW_DIRECTION``, far enough to see all of it."""
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    radius = max(float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) / 2, 0.1)
    meshcat.SetCameraPose(centre + 2.4 * radius * _VIEW_DIRECTION, centre)


def show_configurations_in_meshcat(plant, scene_graph, configurations: np.ndarray,
                                   meshcat=None, *, opacity: float = 0.35,
                                   prefix: str = "particles", frame_camera: bool = True):
    """Draw the plant at each row of ``configurations`` (n, num_positions) in Meshcat.

    Each configuration's moving geometry is drawn with the alpha ``opacity`` (0 < opacity
    <= 1) under ``/{prefix}/{i}``; geometry in the same place in every configuration once,
    opaque, under ``/{prefix}/fixed``; what was drawn under ``/{prefix}`` before is deleted.
    The illustration geometry is drawn (a body's proximity geometry, grey, for a body
    without any). ``meshcat``: draw into this one (a new
    ``StartMeshcat()``, serving on localhost, by default); ``frame_camera`` points the
    camera at the configurations' moving geometry. Returns the Meshcat.
    """
    from pydrake.geometry import Rgba, StartMeshcat

    _check_plant(plant, scene_graph)
    Q = np.asarray(configurations, dtype=float)
    nq = plant.num_positions()
    if Q.ndim == 1:
        Q = Q[None]
    if Q.ndim != 2 or Q.shape[1] != nq or Q.shape[0] == 0:
        raise ValueError(f"`configurations` must be (n >= 1, {nq}) for this plant's {nq} "
                         f"positions, got shape {np.shape(configurations)}")
    if not np.all(np.isfinite(Q)):
        raise ValueError("`configurations` must be finite")
    if not 0 < opacity <= 1:
        raise ValueError(f"`opacity` must be in (0, 1], got {opacity!r}")
    meshcat = StartMeshcat() if meshcat is None else meshcat
    geometry = _drawn_geometry(plant, scene_graph)
    context = plant.CreateDefaultContext()
    poses = []  # per configuration, X_WG of every geometry
    for q in Q:
        plant.SetPositions(context, q)
        poses.append([plant.EvalBodyPoseInWorld(context, g.body) @ g.X_BG for g in geometry])
    meshcat.Delete(f"/{prefix}")
    moving = []
    for j, g in enumerate(geometry):
        first = poses[0][j].GetAsMatrix4()
        fixed = all(np.allclose(p[j].GetAsMatrix4(), first, rtol=0, atol=1e-12)
                    for p in poses[1:])
        rows = [0] if fixed else range(len(Q))
        for i in rows:
            path = f"/{prefix}/fixed/{g.name}" if fixed else f"/{prefix}/{i}/{g.name}"
            a = g.rgba.a() * (1.0 if fixed else opacity)
            meshcat.SetObject(path, g.shape, Rgba(g.rgba.r(), g.rgba.g(), g.rgba.b(), a))
            meshcat.SetTransform(path, poses[i][j])
            if not fixed:
                moving.append(poses[i][j].translation())
    if frame_camera and moving:
        _frame_camera(meshcat, np.array(moving))
    return meshcat


def _position_columns(result: "SvgdResult", plant, positions) -> np.ndarray:
    nq = plant.num_positions()
    if positions is None:
        d = result.particles.shape[1]
        if d != nq:
            raise ValueError(f"the program has {d} decision variables and the plant {nq} "
                             "positions: pass `positions=` (the program's variables for the "
                             "plant's positions, e.g. InverseKinematics.q())")
        return np.arange(nq)
    items = np.asarray(positions, dtype=object).ravel()
    if not all(hasattr(v, "get_id") for v in items):
        raise TypeError("`positions` must be pydrake Variables (the program's variables for "
                        "the plant's positions)")
    columns = np.array([_variable_column(result, v, "positions") for v in items], dtype=int)
    if columns.size != nq:
        raise ValueError(f"`positions` must be the plant's {nq} positions, got "
                         f"{columns.size} variables")
    return columns


def show_particles_in_meshcat(result: "SvgdResult", plant, scene_graph, *,
                              positions: Any = None, meshcat=None,
                              num_shown: int = DEFAULT_SHOWN, opacity: float = 0.35,
                              path: Optional[str] = None):
    """Ghosted configurations of ``result``'s particles in Meshcat
    (:func:`show_configurations_in_meshcat`): the best particle (``result.best_index``) and
    the ``num_shown - 1`` others farthest from each other in the positions.

    ``positions``: the program's variables that are the plant's positions, in
    ``plant.GetPositions`` order (by default every decision variable, when there are
    exactly ``plant.num_positions()``); ``path`` also writes the page
    (:func:`export_meshcat_html`). Returns the Meshcat.
    """
    from .diagnostics import farthest_points

    _check_plant(plant, scene_graph)
    if not (isinstance(num_shown, (int, np.integer)) and num_shown >= 1):
        raise ValueError(f"`num_shown` must be an int >= 1, got {num_shown!r}")
    Q = result.particles[:, _position_columns(result, plant, positions)]
    best = result.best_index
    chosen = [best] + [int(i) for i in farthest_points(Q, num_shown) if i != best]
    meshcat = show_configurations_in_meshcat(plant, scene_graph, Q[chosen[:num_shown]],
                                             meshcat, opacity=opacity)
    if path is not None:
        export_meshcat_html(meshcat, path)
    return meshcat


#: The paths' colours, in order (matplotlib's ``tab10``), repeated past ten paths.
PATH_COLOURS = ((0.122, 0.467, 0.706), (1.0, 0.498, 0.055), (0.173, 0.627, 0.173),
                (0.839, 0.153, 0.157), (0.580, 0.404, 0.741), (0.549, 0.337, 0.294),
                (0.890, 0.467, 0.761), (0.498, 0.498, 0.498), (0.737, 0.741, 0.133),
                (0.090, 0.745, 0.812))
#: The alpha of the robot drawn at the highlighted path's end.
_GHOST_OPACITY = 0.35


def _plant_frame(plant, frame):
    """``frame`` (a Frame of ``plant`` or a frame's name in it) as the plant's Frame."""
    if isinstance(frame, str):
        if not plant.HasFrameNamed(frame):
            from pydrake.multibody.tree import FrameIndex

            names = sorted({plant.get_frame(FrameIndex(i)).name()
                            for i in range(plant.num_frames())})
            shown = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
            raise ValueError(f"`frame`: the plant has no frame named {frame!r} (its frames: "
                             f"{shown})")
        try:
            return plant.GetFrameByName(frame)
        except RuntimeError as error:  # the name is in several model instances
            raise ValueError(f"`frame`: {frame!r} names a frame in more than one model "
                             "instance; pass the Frame (plant.GetFrameByName(name, "
                             "model_instance))") from error
    if not hasattr(frame, "CalcPoseInWorld") or not hasattr(frame, "GetParentPlant"):
        raise TypeError("`frame` must be a Frame of the plant or a frame's name, got "
                        f"{type(frame).__name__}")
    if frame.GetParentPlant() is not plant:
        raise ValueError(f"`frame`: {frame.name()!r} is a frame of another plant")
    return frame


def _check_paths(paths, nq: int) -> np.ndarray:
    P = np.asarray(paths, dtype=float)
    if P.ndim == 2:
        P = P[None]
    if P.ndim != 3 or P.shape[0] == 0 or P.shape[1] < 2 or P.shape[2] != nq:
        raise ValueError(f"`paths` must be (n >= 1, T >= 2, {nq}): T configurations of the "
                         f"plant's {nq} positions along each of n paths, got shape "
                         f"{np.shape(paths)}")
    bad = ~np.all(np.isfinite(P), axis=(1, 2))
    if bad.any():
        raise ValueError(f"`paths` must be finite; paths {np.flatnonzero(bad).tolist()} are "
                         "not")
    return P


def _draw_geometry(meshcat, prefix: str, plant, context, geometry: List[_Geometry],
                   opacity: float) -> None:
    """Set each of ``geometry`` under ``prefix`` at its pose in ``context``, its alpha scaled
    by ``opacity``."""
    from pydrake.geometry import Rgba

    for g in geometry:
        name = f"{prefix}/{g.name}"
        meshcat.SetObject(name, g.shape, Rgba(g.rgba.r(), g.rgba.g(), g.rgba.b(),
                                              g.rgba.a() * opacity))
        meshcat.SetTransform(name, plant.EvalBodyPoseInWorld(context, g.body) @ g.X_BG)


def show_paths_in_meshcat(plant, scene_graph, paths: np.ndarray, frame: Union[str, Any],
                          meshcat=None, *, prefix: str = "paths", line_width: float = 3.0,
                          highlight: Optional[int] = None, frame_camera: bool = True,
                          point: Any = None):
    """Draw where ``frame``'s origin (or ``point``, (3,) in ``frame``) goes along each path
    of joint configurations, in Meshcat.

    ``paths`` (n, T, num_positions): T configurations along each of n trajectories (one
    path may be given as (T, num_positions)); ``frame``: a Frame of ``plant`` or its name
    (e.g. the end effector's). Path i is the polyline through the point's T world positions
    (plant kinematics) under ``/{prefix}/{i}``, width ``line_width`` pixels (WebGL may draw
    1), colour ``PATH_COLOURS[i % 10]``. The geometry of the bodies welded to the world is
    drawn once, opaque, under ``/{prefix}/fixed``; ``highlight=i`` also draws the rest of the
    robot translucent at path i's last configuration under ``/{prefix}/robot``. What was
    under ``/{prefix}`` is deleted first. ``meshcat`` as in
    :func:`show_configurations_in_meshcat`; ``frame_camera`` points the camera at the
    paths. Returns the Meshcat.
    """
    from pydrake.geometry import Rgba, StartMeshcat

    _check_plant(plant, scene_graph)
    P = _check_paths(paths, plant.num_positions())
    frame = _plant_frame(plant, frame)
    p_FP = np.zeros(3) if point is None else np.asarray(point, dtype=float)
    if p_FP.shape != (3,) or not np.all(np.isfinite(p_FP)):
        raise ValueError(f"`point` must be 3 finite coordinates in `frame`, got {point!r}")
    if not (isinstance(line_width, (int, float, np.integer, np.floating))
            and np.isfinite(line_width) and line_width > 0):
        raise ValueError(f"`line_width` must be a positive number, got {line_width!r}")
    if highlight is not None and not (isinstance(highlight, (int, np.integer))
                                      and 0 <= highlight < P.shape[0]):
        raise ValueError(f"`highlight` must be a path's index in [0, {P.shape[0]}), got "
                         f"{highlight!r}")
    geometry = _drawn_geometry(plant, scene_graph)
    welded = {int(b.index()) for b in plant.GetBodiesWeldedTo(plant.world_body())}
    context = plant.CreateDefaultContext()
    meshcat = StartMeshcat() if meshcat is None else meshcat
    meshcat.Delete(f"/{prefix}")
    _draw_geometry(meshcat, f"/{prefix}/fixed", plant, context,
                   [g for g in geometry if int(g.body.index()) in welded], 1.0)
    vertices = []
    for i, path in enumerate(P):
        V = np.empty((3, path.shape[0]))
        for t, q in enumerate(path):
            plant.SetPositions(context, q)
            V[:, t] = frame.CalcPoseInWorld(context) @ p_FP
        rgb = PATH_COLOURS[i % len(PATH_COLOURS)]
        meshcat.SetLine(f"/{prefix}/{i}", V, float(line_width), Rgba(*rgb, 1.0))
        vertices.append(V.T)
    if highlight is not None:
        plant.SetPositions(context, P[highlight, -1])
        _draw_geometry(meshcat, f"/{prefix}/robot", plant, context,
                       [g for g in geometry if int(g.body.index()) not in welded],
                       _GHOST_OPACITY)
    if frame_camera:
        _frame_camera(meshcat, np.concatenate(vertices))
    return meshcat


def show_particle_paths_in_meshcat(result: "SvgdResult", plant, scene_graph,
                                   configurations: Callable[[np.ndarray], np.ndarray],
                                   frame: Union[str, Any], *,
                                   num_shown: int = DEFAULT_SHOWN, meshcat=None,
                                   path: Optional[str] = None, point: Any = None):
    """The paths of ``frame`` for ``result``'s trajectories (:func:`show_paths_in_meshcat`):
    the best particle's (``result.best_index``, highlighted: the robot ghosted at its end)
    and those of the ``num_shown - 1`` others farthest from each other in joint space.

    ``configurations`` maps the particles (n, d) to joint configurations along each
    trajectory, (n, T, num_positions): for a ``KinematicTrajectoryOptimization``
    :func:`kinematic_trajectory_configurations`; for a ``DirectCollocation`` over a plant's
    state, the knots' state columns' first num_positions entries. ``point``: the point of
    ``frame`` drawn (its origin by default); ``path`` also writes the page
    (:func:`export_meshcat_html`). Returns the Meshcat.
    """
    from .diagnostics import farthest_points

    _check_plant(plant, scene_graph)
    if not (isinstance(num_shown, (int, np.integer)) and num_shown >= 1):
        raise ValueError(f"`num_shown` must be an int >= 1, got {num_shown!r}")
    if not callable(configurations):
        raise TypeError("`configurations` must be a function from the particles (n, d) to "
                        "their configurations (n, T, num_positions), got "
                        f"{type(configurations).__name__}")
    n, nq = result.particles.shape[0], plant.num_positions()
    P = np.asarray(configurations(result.particles.copy()), dtype=float)
    if P.ndim != 3 or P.shape[0] != n or P.shape[1] < 2 or P.shape[2] != nq:
        raise ValueError(f"`configurations` must map the ({n}, {result.particles.shape[1]}) "
                         f"particles to ({n}, T >= 2, {nq}) configurations, got shape "
                         f"{P.shape}")
    finite = np.flatnonzero(np.all(np.isfinite(P), axis=(1, 2)))
    if finite.size == 0:
        raise ValueError("`configurations` gave no particle a finite path")
    best = result.best_index if result.best_index in finite else int(finite[0])
    far = finite[farthest_points(P[finite].reshape(finite.size, -1), num_shown)]
    chosen = ([best] + [int(i) for i in far if i != best])[:num_shown]
    meshcat = show_paths_in_meshcat(plant, scene_graph, P[chosen], frame, meshcat,
                                    highlight=0, point=point)
    if path is not None:
        export_meshcat_html(meshcat, path)
    return meshcat


def kinematic_trajectory_configurations(trajopt, num_samples: int = 50
                                        ) -> Callable[[np.ndarray], np.ndarray]:
    """A function from particles of ``trajopt``'s program (columns in
    ``prog.decision_variables()`` order) to their B-splines' positions at ``num_samples``
    evenly spaced path parameters s in [0, 1], (n, num_samples, num_positions): the
    ``configurations`` of :func:`show_particle_paths_in_meshcat` for a
    ``KinematicTrajectoryOptimization`` (the duration only rescales time, not the path)."""
    if not (hasattr(trajopt, "basis") and hasattr(trajopt, "control_points")):
        raise TypeError("`trajopt` must be a pydrake KinematicTrajectoryOptimization, got "
                        f"{type(trajopt).__name__}")
    if not (isinstance(num_samples, (int, np.integer)) and num_samples >= 2):
        raise ValueError(f"`num_samples` must be an int >= 2, got {num_samples!r}")
    basis = trajopt.basis()
    control = trajopt.control_points()  # (num_positions, num_control_points) Variables
    columns = np.asarray(trajopt.prog().FindDecisionVariableIndices(control.ravel()), int)
    s = np.linspace(basis.initial_parameter_value(), basis.final_parameter_value(),
                    int(num_samples))
    B = np.array([[basis.EvaluateBasisFunctionI(i, float(t))
                   for i in range(basis.num_basis_functions())] for t in s])
    d = int(trajopt.prog().num_vars())

    def configurations(particles: np.ndarray) -> np.ndarray:
        X = np.asarray(particles, dtype=float)
        if X.ndim != 2 or X.shape[1] != d:
            raise ValueError(f"the particles must be (n, {d}) for this trajectory "
                             f"optimisation's {d} variables, got shape {X.shape}")
        C = X[:, columns].reshape(X.shape[0], *control.shape)  # (n, nq, ncp)
        return np.einsum("ti,nqi->ntq", B, C)

    return configurations


def export_meshcat_html(meshcat, path: str) -> str:
    """Write Meshcat's scene as a self-contained HTML page (``StaticHtml``); returns path."""
    with open(os.fspath(path), "w") as fh:
        fh.write(meshcat.StaticHtml())
    return os.fspath(path)
