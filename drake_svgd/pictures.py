"""Pictures of a particle set: a pair plot (matplotlib) for any program, and for a
MultibodyPlant program the robot's configurations ghosted in Meshcat.

* :func:`pair_plot`: histograms on the diagonal, scatter plots below it, the particles
  coloured by cost and the infeasible ones marked; a few variables by default.
* :func:`show_configurations_in_meshcat`: every configuration drawn from the plant's
  illustration geometry (SceneGraph's shapes and colours) at the bodies' poses, each
  configuration translucent so several overlap readably; geometry that is in the same place
  in every configuration (the world-welded scene, the robot's base) is drawn once, opaque.
  It sets the objects in Meshcat directly, so any finalized plant registered with a
  SceneGraph works without rebuilding its diagram.
* :func:`show_particles_in_meshcat`: the same for an :class:`~drake_svgd.result.SvgdResult`:
  the best particle and the ones farthest from each other.
* :func:`export_meshcat_html`: Meshcat's scene as one self-contained HTML page
  (``Meshcat.StaticHtml``), viewable offline.
"""
from __future__ import annotations

import os
import re
from typing import TYPE_CHECKING, Any, List, NamedTuple, Optional

import numpy as np

from .inference_data import variable_groups, variable_names

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from .result import SvgdResult

__all__ = ["DEFAULT_PLOT_VARIABLES", "plot_columns", "pair_plot",
           "show_configurations_in_meshcat", "show_particles_in_meshcat",
           "export_meshcat_html"]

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
    """The plant's illustration geometry (its proximity geometry, grey, for a plant that has
    none), in body order."""
    from pydrake.geometry import Role

    geometry = _geometry_with_role(plant, scene_graph, Role.kIllustration)
    if not geometry:
        geometry = _geometry_with_role(plant, scene_graph, Role.kProximity)
    if not geometry:
        raise ValueError("`plant` has no illustration or proximity geometry to draw")
    return geometry


def _geometry_with_role(plant, scene_graph, role) -> List[_Geometry]:
    from pydrake.geometry import Rgba, Role
    from pydrake.multibody.tree import BodyIndex

    inspector = scene_graph.model_inspector()
    default = Rgba(0.9, 0.9, 0.9, 1.0)
    out = []
    for b in range(plant.num_bodies()):
        body = plant.get_body(BodyIndex(b))
        frame = plant.GetBodyFrameIdIfExists(body.index())
        if frame is None:
            continue
        owner = _path_part(plant.GetModelInstanceName(body.model_instance()))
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
    The illustration geometry is drawn (the proximity geometry, grey, for a plant without
    any). ``meshcat``: draw into this one (a new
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


def export_meshcat_html(meshcat, path: str) -> str:
    """Write Meshcat's scene as a self-contained HTML page (``StaticHtml``); returns path."""
    with open(os.fspath(path), "w") as fh:
        fh.write(meshcat.StaticHtml())
    return os.fspath(path)
