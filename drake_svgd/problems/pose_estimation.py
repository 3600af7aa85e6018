"""Stein ICP with table constraints (paper Sec. V-C): scene, partial-view cloud, pose program.

A can (frame O: origin at the centre of its base, +z along its axis) stands off-centre on a
round table (top of radius 0.40 m centred on the world z axis, top surface at z = 0.75 m; see
``models/pose_scene/README.md``). :func:`render_scene_cloud` renders a depth image of the scene
with Drake's VTK renderer from a camera above and to the side, so the can hides a stripe of the
table behind it (the occlusion shadow of the paper's figure), and back-projects it into a world
frame cloud S. :func:`sample_model_cloud` samples the object model O on a cylinder 3 % wider and
5 % shorter than the rendered can (side and top only; the base is never seen); that mismatch is
what the paper credits for the bimodal z marginal. :func:`make_pose_problem` builds the
MathematicalProgram over ``x = [p_WO (3), r (3)]`` with ``R_WO = Exp(r)`` (scaled axis-angle).

Cost (paper Eqs. 19-21, Sec. V-C)::

    f(x) = 1/(1 + N) * sum_i  d(X_WO(x) o_i)   if d < d_max else 0,
    d(q) = min_{s in S} ||s - q||,

over a random subset ``o`` of N model points, redrawn by ``PoseProblem.resample_subset(rng)``.
All ``n * N`` transformed points of a batch go into ONE nearest-neighbour query; the gradient
holds the correspondences fixed (the usual ICP step): with ``u_i = (q_i - s_i) / d_i`` and
``a_i = R o_i``, ``df/dp = sum u_i / (1 + N)`` and ``df/dr = J_l(r)^T sum (a_i x u_i) / (1 + N)``
(from ``Exp(r + e) ~= Exp(J_l(r) e) Exp(r)``).

Note on the truncation: with the paper's "0 otherwise", a pose far from every scene point has
the *lowest* possible cost (0), so ``exp(-alpha f)`` is largest in empty space. The gradient is
the same either way (zero for a truncated point), so SVGD directions do not change, but a line
search on f, or the density itself, does. ``outlier_cost="d_max"`` saturates instead
(``min(d, d_max)``), which makes empty space the least likely region.

Nearest neighbours: scipy's cKDTree with ``distance_upper_bound=d_max``. On a broad initial
set most transformed points are far from the scene, and the bound makes their queries cheap
(without it they dominate); with it cKDTree keeps pace with open3d's batched
``NearestNeighborSearch`` single-threaded on shared cores, and the truncation comes for free
(docs/measurements.md gives the per-query times). open3d is used where it is the right tool: voxel
down-sampling (and optional normals) of the scene cloud.

A render with RenderEngineVtk (EGL, headless) is cheap once warm; the first render of a new
diagram pays VTK's set-up (docs/measurements.md gives the times of ``render_scene_cloud``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import hat, so3_exp, so3_left_jacobian, so3_log
from . import _check_particles
from .arm_ik import models_dir

__all__ = [
    "MODELS_DIR",
    "TABLE_RADIUS",
    "TABLE_HEIGHT",
    "CAN_RADIUS",
    "CAN_HEIGHT",
    "DEFAULT_p_WO",
    "SceneMetadata",
    "PoseProblem",
    "PoseErrors",
    "render_scene_cloud",
    "sample_model_cloud",
    "make_pose_problem",
    "icp_cost_batch",
    "capture_cost_batch",
    "upright_residual_batch",
    "tilt_angle",
    "yaw_angle",
    "euler_to_axis_angle",
    "RestorationReport",
    "restore_table_constraints",
    "table_violations",
    "TableProjection",
]

MODELS_DIR = Path(models_dir()) / "pose_scene"
#: Numbers from models/pose_scene/*.sdf.
TABLE_RADIUS = 0.40
TABLE_HEIGHT = 0.75
CAN_RADIUS = 0.033
CAN_HEIGHT = 0.122
#: The can's base centre in the world: off-centre, so the shadow stays on the table.
DEFAULT_p_WO = (0.06, 0.04, TABLE_HEIGHT)
#: Camera above and to the side of the table (-x, -y), looking at the table centre.
DEFAULT_p_WC = (-0.80, -0.25, 1.45)
DEFAULT_CAMERA_TARGET = (0.0, 0.0, TABLE_HEIGHT)
#: Stein ICP's initial Euler ranges (Maken et al.), quoted in the paper's Sec. V-C.
STEIN_ICP_ROLL_PITCH = 0.043825
STEIN_ICP_YAW = 0.1753
INITIAL_KINDS = ("broad", "stein_icp")
OUTLIER_COSTS = ("zero", "d_max")


# --------------------------------------------------------------------------- scene and data
@dataclass(frozen=True)
class SceneMetadata:
    """What :func:`render_scene_cloud` knows besides the points.

    ``X_WO`` and ``X_WC`` are 4x4 homogeneous transforms (true can pose, camera pose; camera
    frame C is Drake's: +z forward, +x right, +y down). ``normals`` are open3d estimates for
    the returned points (None if not requested).
    """

    X_WO: np.ndarray
    X_WC: np.ndarray
    width: int
    height: int
    fov_y: float
    focal_x: float
    focal_y: float
    center_x: float
    center_y: float
    noise_std: float
    voxel_size: Optional[float]
    num_valid_pixels: int
    render_seconds: float
    first_render_seconds: float
    normals: Optional[np.ndarray] = field(default=None, repr=False)

    @property
    def p_WO(self) -> np.ndarray:
        return self.X_WO[:3, 3].copy()

    @property
    def p_WC(self) -> np.ndarray:
        return self.X_WC[:3, 3].copy()


def look_at(p_WC: Sequence[float], p_WTarget: Sequence[float]) -> np.ndarray:
    """4x4 camera pose X_WC with Drake's camera axes (+z at the target, +y towards the floor)."""
    eye, target = np.asarray(p_WC, float), np.asarray(p_WTarget, float)
    forward = target - eye
    if np.linalg.norm(forward) < 1e-9:
        raise ValueError("camera position and target coincide; received "
                         f"p_WC={eye.tolist()}, target={target.tolist()}")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("camera looks straight up or down; the 'right' axis is undefined")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    X = np.eye(4)
    X[:3, :3] = np.column_stack([right, down, forward])
    X[:3, 3] = eye
    return X


def render_scene_cloud(seed: int, noise_std: float = 0.001,
                       p_WO: Sequence[float] = DEFAULT_p_WO, can_yaw: float = 0.0,
                       p_WC: Sequence[float] = DEFAULT_p_WC,
                       camera_target: Sequence[float] = DEFAULT_CAMERA_TARGET,
                       width: int = 640, height: int = 480, fov_y: float = np.pi / 4,
                       voxel_size: Optional[float] = 0.004, crop_tolerance: float = 0.004,
                       estimate_normals: bool = False) -> Tuple[np.ndarray, SceneMetadata]:
    """Render the table and can with Drake (RenderEngineVtk) and return a world-frame cloud.

    The depth image is back-projected with the pinhole intrinsics and ``X_WC``; invalid
    pixels (Drake marks too-far as +inf and too-near as 0) are dropped. Gaussian noise of
    ``noise_std`` (m) is added along each pixel's ray (depth noise, as an RGB-D sensor has),
    drawn from ``numpy.random.default_rng(seed)``. Points below the table top (by more than
    ``crop_tolerance``) or outside its radius are removed, leaving the table top and the can's
    visible side and top. ``voxel_size`` (m) voxel-filters with open3d; None keeps every point.

    Returns
    -------
    S : (N, 3) array
        Scene cloud in the world frame.
    metadata : SceneMetadata
        True can pose, camera pose and intrinsics, timings.
    """
    from pydrake.geometry import (
        ClippingRange,
        DepthRange,
        DepthRenderCamera,
        MakeRenderEngineVtk,
        RenderCameraCore,
        RenderEngineVtkParams,
    )
    from pydrake.math import RigidTransform, RollPitchYaw
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.sensors import CameraInfo

    if noise_std < 0.0 or not np.isfinite(noise_std):
        raise ValueError(f"`noise_std` must be finite and >= 0; received {noise_std!r}")
    if width < 2 or height < 2:
        raise ValueError(f"image size must be at least 2x2; received {width}x{height}")
    if not 0.0 < fov_y < np.pi:
        raise ValueError(f"`fov_y` must be in (0, pi); received {fov_y!r}")
    if voxel_size is not None and voxel_size <= 0.0:
        raise ValueError(f"`voxel_size` must be positive or None; received {voxel_size!r}")
    p_WO = np.asarray(p_WO, float)
    if p_WO.shape != (3,):
        raise ValueError(f"`p_WO` must have 3 entries; received shape {p_WO.shape}")

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    parser = Parser(plant)
    table = parser.AddModels(str(MODELS_DIR / "round_table.sdf"))[0]
    can = parser.AddModels(str(MODELS_DIR / "can.sdf"))[0]
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("table", table))
    plant.Finalize()
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    X_WO = RigidTransform(RollPitchYaw(0.0, 0.0, can_yaw), p_WO)
    plant.SetFreeBodyPose(plant.GetMyMutableContextFromRoot(context),
                          plant.GetBodyByName("can", can), X_WO)

    intrinsics = CameraInfo(width, height, fov_y)
    camera = DepthRenderCamera(
        RenderCameraCore("vtk", intrinsics, ClippingRange(0.05, 10.0), RigidTransform()),
        DepthRange(0.1, 8.0))
    X_WC = look_at(p_WC, camera_target)
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    X_WC_drake = RigidTransform(X_WC)
    t0 = time.perf_counter()
    query.RenderDepthImage(camera, scene_graph.world_frame_id(), X_WC_drake)
    t1 = time.perf_counter()
    image = query.RenderDepthImage(camera, scene_graph.world_frame_id(), X_WC_drake)
    t2 = time.perf_counter()

    depth = np.array(image.data, dtype=float, copy=True)[:, :, 0]
    valid = np.isfinite(depth) & (depth > 0.0)
    v, u = np.nonzero(valid)
    rng = np.random.default_rng(seed)
    z = depth[v, u]
    # Depth noise along the ray: scale the ray so its z-component is perturbed.
    z_noisy = z + rng.normal(scale=noise_std, size=z.shape) if noise_std > 0 else z
    p_CP = np.column_stack([(u - intrinsics.center_x()) * z_noisy / intrinsics.focal_x(),
                            (v - intrinsics.center_y()) * z_noisy / intrinsics.focal_y(),
                            z_noisy])
    p_WP = p_CP @ X_WC[:3, :3].T + X_WC[:3, 3]
    keep = ((p_WP[:, 2] >= TABLE_HEIGHT - crop_tolerance)
            & (np.hypot(p_WP[:, 0], p_WP[:, 1]) <= TABLE_RADIUS))
    S = p_WP[keep]

    normals = None
    if voxel_size is not None or estimate_normals:
        import open3d as o3d

        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(S))
        if voxel_size is not None:
            cloud = cloud.voxel_down_sample(voxel_size)
        if estimate_normals:
            radius = 4.0 * (voxel_size if voxel_size is not None else 0.003)
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
            cloud.orient_normals_towards_camera_location(X_WC[:3, 3])
            normals = np.asarray(cloud.normals).copy()
        S = np.asarray(cloud.points).copy()

    metadata = SceneMetadata(
        X_WO=X_WO.GetAsMatrix4(), X_WC=X_WC, width=width, height=height, fov_y=fov_y,
        focal_x=intrinsics.focal_x(), focal_y=intrinsics.focal_y(),
        center_x=intrinsics.center_x(), center_y=intrinsics.center_y(),
        noise_std=noise_std, voxel_size=voxel_size, num_valid_pixels=int(valid.sum()),
        render_seconds=t2 - t1, first_render_seconds=t1 - t0, normals=normals)
    return S, metadata


def sample_model_cloud(num_points: int, rng: np.random.Generator,
                       radius: float = 1.03 * CAN_RADIUS,
                       height: float = 0.95 * CAN_HEIGHT, base: bool = False) -> np.ndarray:
    """Object model O: points uniform by area on a cylinder's side and top, in frame O.

    Frame O has its origin at the base centre and +z along the axis. The base disc is left
    out by default (it rests on the table, never visible); ``base=True`` samples it too (a
    whole cylinder's surface). The default size differs from the rendered can (+3 % radius,
    -5 % height) on purpose: the paper's bimodal z comes from such a mismatch.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"`rng` must be a numpy.random.Generator; received {type(rng).__name__}")
    if num_points < 1:
        raise ValueError(f"`num_points` must be >= 1; received {num_points}")
    if radius <= 0.0 or height <= 0.0:
        raise ValueError(f"`radius` and `height` must be positive; received {radius}, {height}")
    side_area, disc_area = 2 * np.pi * radius * height, np.pi * radius**2
    total = side_area + disc_area * (2 if base else 1)
    u = rng.uniform(size=num_points)
    on_side = u < side_area / total
    on_base = u >= (side_area + disc_area) / total     # empty unless base
    phi = rng.uniform(0.0, 2 * np.pi, size=num_points)
    rho = np.where(on_side, radius, radius * np.sqrt(rng.uniform(size=num_points)))
    z = np.where(on_side, rng.uniform(0.0, height, size=num_points),
                 np.where(on_base, 0.0, height))
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


# --------------------------------------------------------------------------- batch functions
def icp_cost_batch(Z: np.ndarray, kdtree: cKDTree, scene_cloud: np.ndarray,
                   model_subset: np.ndarray, d_max: float, outlier_cost: str = "zero",
                   workers: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """Truncated ICP cost and its gradient (correspondences fixed) at ``n`` poses.

    Parameters
    ----------
    Z : (n, 6) array
        Poses ``[p_WO, r]``.
    kdtree, scene_cloud
        The scene cloud S and a cKDTree built on it.
    model_subset : (N, 3) array
        The current random subset o of the model cloud, in frame O.
    d_max : float
        Truncation distance.
    outlier_cost : {"zero", "d_max"}
        What a point with ``d >= d_max`` contributes: 0 (paper) or ``d_max`` (saturated).

    Returns
    -------
    values : (n,) array and gradient : (n, 6) array.
    """
    Z = _check_particles(Z, 6, "Z")
    if outlier_cost not in OUTLIER_COSTS:
        raise ValueError(f"`outlier_cost` must be one of {OUTLIER_COSTS}; "
                         f"received {outlier_cost!r}")
    o = np.asarray(model_subset, float)
    n, N = Z.shape[0], o.shape[0]
    R = so3_exp(Z[:, 3:])
    a = np.einsum("kab,mb->kma", R, o)                       # R o_i, (n, N, 3)
    q = a + Z[:, None, :3]
    # One query for all n * N points; beyond d_max the tree stops early and returns inf.
    d, idx = kdtree.query(q.reshape(-1, 3), k=1, distance_upper_bound=d_max, workers=workers)
    d = d.reshape(n, N)
    inlier = d < d_max
    scale = 1.0 / (1.0 + N)
    d_in = np.where(inlier, d, 0.0)
    values = scale * d_in.sum(axis=1)
    if outlier_cost == "d_max" and np.isfinite(d_max):   # no outliers without a truncation
        values = values + scale * d_max * (~inlier).sum(axis=1)
    s = scene_cloud[np.where(inlier.ravel(), idx, 0)].reshape(n, N, 3)
    positive = inlier & (d > 0.0)
    u = np.where(positive[..., None], (q - s) / np.where(positive, d, 1.0)[..., None], 0.0)
    grad_p = scale * u.sum(axis=1)
    grad_r = scale * np.einsum("kba,kb->ka", so3_left_jacobian(Z[:, 3:]),
                               np.cross(a, u).sum(axis=1))
    return values, np.hstack([grad_p, grad_r])


def capture_cost_batch(Z: np.ndarray, object_tree: cKDTree, object_cloud: np.ndarray,
                       model_subset: np.ndarray, model_tree: cKDTree, model_cloud: np.ndarray,
                       object_subset: np.ndarray, workers: int = 1
                       ) -> Tuple[np.ndarray, np.ndarray]:
    """Symmetric, untruncated distance between the model and the object's points.

    ``f = 1/(1+N) sum_i d(X o_i, S_obj) + 1/(1+M) sum_j d(s_j, X O)``: the model subset to
    the object's scene points, plus a subset ``s`` of those points to the transformed model
    (queried in frame O: ``X^-1 s_j`` against a tree on O, all n * M in one query). The
    second term is what stops a model from resting on top of the real can or hovering above
    it (the object's lower points pull it down); the first alone lets it. Gradients with
    correspondences fixed: both terms are ``|q - s|`` with ``q = R o + p`` for the matched
    pair, so they share :func:`icp_cost_batch`'s formulas.
    """
    Z = _check_particles(Z, 6, "Z")
    values, grad = icp_cost_batch(Z, object_tree, object_cloud, model_subset, np.inf,
                                  "d_max", workers)
    s = np.asarray(object_subset, float)
    n, M = Z.shape[0], s.shape[0]
    R = so3_exp(Z[:, 3:])
    local = np.einsum("kba,kmb->kma", R, s[None, :, :] - Z[:, None, :3])    # R^T (s - p)
    d, idx = model_tree.query(local.reshape(-1, 3), k=1, workers=workers)
    d = d.reshape(n, M)
    a = np.einsum("kab,kmb->kma", R, model_cloud[idx].reshape(n, M, 3))       # R o*
    q = a + Z[:, None, :3]
    positive = d > 0.0
    u = np.where(positive[..., None], (q - s[None]) / np.where(positive, d, 1.0)[..., None],
                 0.0)
    scale = 1.0 / (1.0 + M)
    grad_r = scale * np.einsum("kba,kb->ka", so3_left_jacobian(Z[:, 3:]),
                               np.cross(a, u).sum(axis=1))
    return (values + scale * d.sum(axis=1),
            grad + np.hstack([scale * u.sum(axis=1), grad_r]))


def _swing_factors(theta: np.ndarray):
    """``phi = theta / sin(theta)`` and ``psi = (sin t - t cos t) / sin^3 t``, safe at 0."""
    t2 = theta * theta
    small = theta < 0.05
    safe = np.where(small, 1.0, theta)
    sin = np.sin(safe)
    phi = np.where(small, 1 + t2 / 6 + 7 * t2**2 / 360 + 31 * t2**3 / 15120, safe / sin)
    psi = np.where(small, 1 / 3 + 2 * t2 / 15 + 2 * t2**2 / 63 + 4 * t2**3 / 675,
                   (sin - safe * np.cos(safe)) / sin**3)
    return phi, psi


def upright_residual_batch(r: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Tilt residual h(r) (n, 2) and Jacobian (n, 2, 3); h = 0 exactly when R(r) e_z = e_z.

    ``h`` is the x, y part of the swing rotation vector: the minimal rotation taking e_z to
    the object axis ``a = R(r) e_z``, ``h = theta / sin(theta) * (-a_y, a_x)`` with
    ``theta = atan2(|a_xy|, a_z)`` the tilt angle. For a pure tilt ``r = (r_x, r_y, 0)``,
    ``h = (r_x, r_y)``: the paper's ``log(T)_{x,y} = 0``. Unlike ``(a_x, a_y) = 0`` this is
    not also zero for an upside-down object (theta = pi), where instead it is singular.
    """
    r = _check_particles(r, 3, "r")
    a = so3_exp(r)[:, :, 2]
    da = -hat(a) @ so3_left_jacobian(r)                     # d(R e_z)/dr, (n, 3, 3)
    s = np.hypot(a[:, 0], a[:, 1])
    c = a[:, 2]
    theta = np.arctan2(s, c)
    if np.any(np.pi - theta < 1e-9):
        raise ValueError("upright residual is singular for an upside-down object "
                         "(tilt angle pi); received a particle with tilt "
                         f"{theta.max():.12f} rad")
    phi, psi = _swing_factors(theta)
    h = np.column_stack([-phi * a[:, 1], phi * a[:, 0]])
    dphi = psi[:, None] * (c[:, None] * (a[:, 0, None] * da[:, 0] + a[:, 1, None] * da[:, 1])
                           - (s * s)[:, None] * da[:, 2])
    J = np.stack([-(phi[:, None] * da[:, 1] + a[:, 1, None] * dphi),
                  phi[:, None] * da[:, 0] + a[:, 0, None] * dphi], axis=1)
    return h, J


def tilt_angle(X: np.ndarray) -> np.ndarray:
    """Angle (rad) between the object axis R e_z and the world vertical, per pose (n,)."""
    X = _check_particles(X, 6, "X")
    a = so3_exp(X[:, 3:])[:, :, 2]
    return np.arctan2(np.hypot(a[:, 0], a[:, 1]), a[:, 2])


def yaw_angle(X: np.ndarray) -> np.ndarray:
    """Yaw (rad) of the ZYX (roll-pitch-yaw) Euler angles of R(r), per pose (n,)."""
    X = _check_particles(X, 6, "X")
    R = so3_exp(X[:, 3:])
    return np.arctan2(R[:, 1, 0], R[:, 0, 0])


def euler_to_axis_angle(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Scaled axis-angle (n, 3) of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (Drake's RollPitchYaw)."""
    roll, pitch, yaw = (np.asarray(v, float) for v in (roll, pitch, yaw))
    ex = np.column_stack([roll, np.zeros_like(roll), np.zeros_like(roll)])
    ey = np.column_stack([np.zeros_like(pitch), pitch, np.zeros_like(pitch)])
    ez = np.column_stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw])
    R = so3_exp(ez) @ so3_exp(ey) @ so3_exp(ex)
    return so3_log(R)


# --------------------------------------------------------------------------- restoration
@dataclass(frozen=True)
class RestorationReport:
    """What the final restoration did (see :func:`restore_table_constraints`).

    ``max_tilt_before`` / ``max_tilt_after``: the largest tilt angle (rad) of the particles'
    axes from vertical; ``max_rotation_change`` / ``max_position_change``: how far the
    restoration moved any particle (geodesic angle in rad, metres); ``max_violation``: the
    largest upright residual or disc excess afterwards.
    """

    num_moved: int
    iterations: int
    max_tilt_before: float
    max_tilt_after: float
    max_rotation_change: float
    max_position_change: float
    max_violation: float


def restore_table_constraints(problem: "PoseProblem", X: np.ndarray
                              ) -> Tuple[np.ndarray, RestorationReport]:
    """Exact projection of every particle onto the constraint set (the method's last step).

    The three constraints act on separate coordinates, and each has a closed-form nearest
    point: the rotation becomes the nearest rotation about the vertical in the chordal
    (Frobenius) metric, ``R -> Rz(psi)`` with ``psi = atan2(R_10 - R_01, R_00 + R_11)``,
    written ``r = (0, 0, psi)``, so the tilt components are exactly 0; ``(x, y)`` is scaled
    back into the table's disc if outside; ``z`` is raised to the table top if below.
    Particles already feasible move by rounding only (their rotation is re-expressed).

    Why not the core's Gauss-Newton restoration (``stein/restoration.py``)? Measured: it
    leaves a particle stuck at a corner of the rotation box (``|r_i| = pi``) infeasible,
    because its steps freeze coordinates on a bound; the projection has no such case.
    """
    X = _check_particles(X, 6, "X")
    R = so3_exp(X[:, 3:])
    psi = np.arctan2(R[:, 1, 0] - R[:, 0, 1], R[:, 0, 0] + R[:, 1, 1])
    Y = X.copy()
    Y[:, 3:5] = 0.0
    Y[:, 5] = psi
    rho = np.hypot(X[:, 0], X[:, 1])
    outside = rho > problem.table_radius
    Y[outside, :2] *= (problem.table_radius / rho[outside])[:, None]
    Y[:, 2] = np.maximum(X[:, 2], problem.table_height)
    R_new = so3_exp(Y[:, 3:])
    dR = np.linalg.norm(so3_log(np.einsum("kba,kbc->kac", R, R_new)), axis=1)
    dp = np.linalg.norm(Y[:, :3] - X[:, :3], axis=1)
    return Y, RestorationReport(
        num_moved=int(np.sum((dR > 1e-12) | (dp > 0.0))), iterations=1,
        max_tilt_before=float(tilt_angle(X).max()),
        max_tilt_after=float(tilt_angle(Y).max()),
        max_rotation_change=float(dR.max()), max_position_change=float(dp.max()),
        max_violation=float(max(np.abs(upright_residual_batch(Y[:, 3:])[0]).max(),
                                np.max(Y[:, 0] ** 2 + Y[:, 1] ** 2 - problem.table_radius**2,
                                       initial=0.0))))


def table_violations(problem, X: np.ndarray) -> np.ndarray:
    """Per-particle max violation (n,) of the table constraints, in closed form.

    The same number the solver's verdict gives for the constrained program (the largest of
    ``|h(r)|``, ``x^2 + y^2 - table_radius^2``, ``table_height - z``, ``|r_i| -
    rotation_bound`` and 0), without evaluating its ICP cost: a part of the run that needs
    only feasibility does not pay (nor count) nearest-neighbour queries. ``problem`` is
    anything with ``table_radius``, ``table_height`` and ``rotation_bound`` (None: no box),
    e.g. a :class:`PoseProblem` or a :class:`TableProjection`. A pose tilted to within 1e-9
    of upside down, where ``h`` is singular, counts its tilt angle (about pi) instead.
    """
    X = _check_particles(X, 6, "X")
    tilt = tilt_angle(X)
    regular = np.pi - tilt >= 1e-9
    upright = tilt.copy()
    if regular.any():
        upright[regular] = np.abs(upright_residual_batch(X[regular, 3:])[0]).max(axis=1)
    v = np.maximum(upright, X[:, 0] ** 2 + X[:, 1] ** 2 - problem.table_radius ** 2)
    v = np.maximum(v, problem.table_height - X[:, 2])
    if problem.rotation_bound is not None:
        v = np.maximum(v, np.abs(X[:, 3:]).max(axis=1) - problem.rotation_bound)
    return np.maximum(v, 0.0)


@dataclass(frozen=True)
class TableProjection:
    """Finish part: :func:`restore_table_constraints` on every particle, inside the run.

    ``SvgdOptions(finish=(problem.projection(),))`` makes the closed-form projection the
    last move of ``SvgdSolver().Solve``, so the result's particles, violations, costs and
    status are those of the projected set. Unlike ``stein.finish.Project`` (infeasible
    particles only) it moves every particle: one within the tolerance still has a tilt up
    to it, and the projection makes every tilt exactly 0 (the paper's "exactly zero for all
    particles"); on a particle already exactly upright it is the identity up to rounding.

    The part protocol is ``part(problem, X, tolerance, rng) -> (X_new, report)``; the
    report (``result.restoration["finish"]``) keeps what only the particles before the
    projection show: how many were feasible (``num_feasible_before``, by
    :func:`table_violations`) and upright (``num_upright_before``: tilt <= tolerance), the
    largest tilt before and after, and the largest rotation and position changes.
    Nothing here evaluates the program (no cost, no nearest-neighbour query).
    """

    table_radius: float
    table_height: float
    rotation_bound: Optional[float] = None
    name = "table_projection"

    def __call__(self, problem, X, tolerance, rng=None):
        X = _check_particles(X, 6, "X")
        before = table_violations(self, X)
        tilt_before = tilt_angle(X)
        Y, restoration = restore_table_constraints(self, X)
        after = table_violations(self, Y)
        return Y, {"name": self.name, "num_projected": int(X.shape[0]),
                   "num_restored": restoration.num_moved,
                   "num_feasible_before": int(np.sum(before <= tolerance)),
                   "num_upright_before": int(np.sum(tilt_before <= tolerance)),
                   "num_infeasible": int(np.sum(after > tolerance)),
                   "max_tilt_before": restoration.max_tilt_before,
                   "max_tilt_after": restoration.max_tilt_after,
                   "max_rotation_change": restoration.max_rotation_change,
                   "max_position_change": restoration.max_position_change,
                   "max_displacement": float(np.linalg.norm(Y - X, axis=1).max(initial=0.0)),
                   "max_violation": float(after.max(initial=0.0))}


# --------------------------------------------------------------------------- the program
class _CostStage:
    """Which cost the program's binding evaluates now: the paper's, or the capture cost of
    the broad start; and the nearest-neighbour trees both use."""

    def __init__(self, trees: dict):
        self.trees = trees
        self.name = "paper"

    def set(self, name: str) -> None:
        if name not in ("paper", "capture"):
            raise ValueError(f"cost stage must be 'paper' or 'capture'; received {name!r}")
        self.name = name


class _Subset:
    """The current random model subset: the one piece of state a stochastic cost needs."""

    def __init__(self, model_cloud: np.ndarray, subset_size: int, rng: np.random.Generator,
                 object_cloud: Optional[np.ndarray] = None):
        self.model_cloud = model_cloud
        self.object_cloud = object_cloud
        self.subset_size = subset_size
        self.points = np.empty((0, 3))
        self.object_points = np.empty((0, 3))
        self.resample(rng)

    def resample(self, rng: np.random.Generator) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError("`rng` must be a numpy.random.Generator; received "
                            f"{type(rng).__name__}")
        idx = rng.choice(self.model_cloud.shape[0], size=self.subset_size, replace=False)
        self.points = self.model_cloud[idx]
        if self.object_cloud is not None:   # the capture cost's subset of the object's points
            m = min(self.subset_size, self.object_cloud.shape[0])
            self.object_points = self.object_cloud[
                rng.choice(self.object_cloud.shape[0], size=m, replace=False)]


@dataclass(frozen=True)
class PoseErrors:
    """Per-particle errors against the true pose (all (n,) except ``position``, (n, 3))."""

    position: np.ndarray          # p_WO - p_WO_true
    position_norm: np.ndarray
    axis_angle: np.ndarray        # angle between the object axes (yaw-free; the can is symmetric)
    rotation_angle: np.ndarray    # full geodesic angle of R_true^T R


@dataclass(frozen=True)
class PoseProblem:
    """The pose program and what the experiment needs around it.

    Attributes
    ----------
    prog : MathematicalProgram
        Decision variables ``variables = [p_WO (3), r (3)]``; one vectorised ICP cost and,
        when ``constrained``, the table constraints (see :func:`make_pose_problem`).
    cost_batch : callable
        ``Z (n, 6) -> (values (n,), gradient (n, 6))`` at the current subset.
    upright_batch : callable or None
        ``r (n, 3) -> (h (n, 2), J (n, 2, 3))``, the equality attached to ``prog``.
    resample_subset : callable
        ``resample_subset(rng)`` draws a new model subset; call once per SVGD iteration.
    rotation_bound : float or None
        The box ``|r_i| <= rotation_bound`` of the constrained program (None: no box, or
        unconstrained).
    """

    prog: object
    variables: np.ndarray
    scene_cloud: np.ndarray
    model_cloud: np.ndarray
    kdtree: cKDTree
    subset_size: int
    d_max: float
    table_height: float
    table_radius: float
    constrained: bool
    outlier_cost: str
    cost_batch: Callable[[np.ndarray], Tuple[np.ndarray, np.ndarray]]
    upright_batch: Optional[Callable[[np.ndarray], Tuple[np.ndarray, np.ndarray]]]
    resample_subset: Callable[[np.random.Generator], None]
    bindings: dict
    position_low: np.ndarray
    position_high: np.ndarray
    X_WO_true: Optional[np.ndarray] = None
    capture_cloud: Optional[np.ndarray] = None
    rotation_bound: Optional[float] = None
    _subset: _Subset = field(default=None, repr=False)
    _stage: _CostStage = field(default=None, repr=False)

    @property
    def cost_stage(self) -> str:
        """``"paper"`` (truncated distance to the whole cloud) or ``"capture"``."""
        return self._stage.name

    def set_cost_stage(self, name: str) -> None:
        """Switch the cost between ``"paper"`` and ``"capture"`` (see :func:`make_pose_problem`);
        the program's cost binding follows, as for :meth:`resample`."""
        self._stage.set(name)

    @property
    def trees(self) -> dict:
        """The nearest-neighbour structures by stage (built by ``nearest_neighbours``)."""
        return dict(self._stage.trees)

    def restore(self, X: np.ndarray) -> Tuple[np.ndarray, "RestorationReport"]:
        """Exact restoration onto the constraint set: see :func:`restore_table_constraints`."""
        return restore_table_constraints(self, X)

    def projection(self) -> "TableProjection":
        """The closed-form projection as a finish part of the run
        (``SvgdOptions(finish=(problem.projection(),))``): see :class:`TableProjection`."""
        if not self.constrained:
            raise ValueError("projection() is for the constrained program (make_pose_problem("
                             "constrained=True)); this one has no table constraints")
        return TableProjection(self.table_radius, self.table_height, self.rotation_bound)

    @property
    def position_variables(self) -> np.ndarray:
        return self.variables[:3]

    @property
    def rotation_variables(self) -> np.ndarray:
        return self.variables[3:]

    @property
    def model_subset(self) -> np.ndarray:
        """The model points the cost uses now (N, 3), frame O."""
        return self._subset.points

    def resample(self, rng: np.random.Generator) -> None:
        """Draw a new model subset (same as ``resample_subset``)."""
        self.resample_subset(rng)

    def initial_particles(self, n: int, rng: np.random.Generator,
                          kind: str = "broad") -> np.ndarray:
        """Initial poses (n, 6), positions uniform in ``[position_low, position_high]``.

        ``"broad"`` (paper): axis-angle uniform in the ball of radius pi. ``"stein_icp"``:
        roll, pitch uniform in +-0.043825 and yaw in +-0.1753 (Stein ICP), as axis-angle.
        """
        if kind not in INITIAL_KINDS:
            raise ValueError(f"`kind` must be one of {INITIAL_KINDS}; received {kind!r}")
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"`n` must be a positive int; received {n!r}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError("`rng` must be a numpy.random.Generator; received "
                            f"{type(rng).__name__}")
        p = rng.uniform(self.position_low, self.position_high, size=(n, 3))
        if kind == "broad":
            direction = rng.normal(size=(n, 3))
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            r = direction * (np.pi * np.cbrt(rng.uniform(size=(n, 1))))
        else:
            r = euler_to_axis_angle(rng.uniform(-STEIN_ICP_ROLL_PITCH, STEIN_ICP_ROLL_PITCH, n),
                                    rng.uniform(-STEIN_ICP_ROLL_PITCH, STEIN_ICP_ROLL_PITCH, n),
                                    rng.uniform(-STEIN_ICP_YAW, STEIN_ICP_YAW, n))
        return np.hstack([p, r])

    def pose_errors(self, X: np.ndarray) -> PoseErrors:
        """Errors of poses ``X`` (n, 6) against ``X_WO_true``."""
        if self.X_WO_true is None:
            raise ValueError("pose_errors needs the true pose: pass `X_WO_true` to "
                             "make_pose_problem (e.g. metadata.X_WO)")
        X = _check_particles(X, 6, "X")
        R_true, p_true = self.X_WO_true[:3, :3], self.X_WO_true[:3, 3]
        R = so3_exp(X[:, 3:])
        dp = X[:, :3] - p_true
        cos_axis = np.clip(R[:, :, 2] @ R_true[:, 2], -1.0, 1.0)
        rel = np.einsum("ba,kbc->kac", R_true, R)
        return PoseErrors(position=dp, position_norm=np.linalg.norm(dp, axis=1),
                          axis_angle=np.arccos(cos_axis),
                          rotation_angle=np.linalg.norm(so3_log(rel), axis=1))

    def tilt(self, X: np.ndarray) -> np.ndarray:
        """Tilt angle (rad) of each pose's axis from vertical (n,)."""
        return tilt_angle(X)

    def yaw(self, X: np.ndarray) -> np.ndarray:
        """ZYX yaw (rad) of each pose (n,)."""
        return yaw_angle(X)


def make_pose_problem(scene_cloud: np.ndarray, model_cloud: np.ndarray, subset_size: int = 100,
                      d_max: float = 0.05, table_height: float = TABLE_HEIGHT,
                      table_radius: float = TABLE_RADIUS,
                      rng: Optional[np.random.Generator] = None, constrained: bool = True,
                      outlier_cost: str = "zero", rotation_bound: Optional[float] = np.pi,
                      X_WO_true: Optional[np.ndarray] = None,
                      position_box: Optional[Tuple[Sequence[float], Sequence[float]]] = None,
                      workers: int = 1, capture_margin: float = 0.01,
                      nearest_neighbours: Callable[[np.ndarray], cKDTree] = cKDTree
                      ) -> PoseProblem:
    """Build the Stein ICP program over ``x = [p_WO, r]`` (paper Sec. V-C).

    Cost: the truncated ICP cost (module docstring), attached with
    ``drake_svgd.evaluators.AddVectorizedCost``. With ``constrained=True``:

    * above the table: bound ``z >= table_height`` (frame O's origin is the can's base);
    * on the table: QuadraticConstraint ``x^2 + y^2 <= table_radius^2``;
    * upright: the vector equality ``h(r) = 0`` of :func:`upright_residual_batch` (the
      tilt part of the swing rotation; exactly the set of rotations about z), attached with
      ``AddVectorizedConstraint``;
    * ``|r_i| <= rotation_bound`` (box): keeps particles in the chart |r| < 2 pi where
      ``Exp`` is a local diffeomorphism (J_l is singular at |r| = 2 pi). None drops it.

    ``constrained=False`` gives the paper's unconstrained comparison: cost only, no bounds.

    Parameters
    ----------
    rng : numpy.random.Generator
        Draws the first model subset (required).
    X_WO_true : (4, 4) array, optional
        True pose for :meth:`PoseProblem.pose_errors`.
    position_box : (low, high), optional
        Box for initial positions; default the table's square, z up to 0.25 m above the top.
    capture_margin
        The capture cost (``problem.set_cost_stage("capture")``,
        :func:`capture_cost_batch`) compares the model with the scene points more than
        ``capture_margin`` above the table top (the object's points: the table's plane is
        known, it is a constraint), both ways and untruncated. The paper's cost has no pull
        across the table: a can farther than ~d_max from the real one sees only the flat
        table top, so from a table-wide start most particles never feel the object; the
        capture cost pulls every particle towards the object's points from anywhere.
    nearest_neighbours : callable
        ``nearest_neighbours(points) -> tree`` with cKDTree's ``query``; default cKDTree.
        Inject e.g. a timing subclass.
    """
    from pydrake.solvers import MathematicalProgram

    S = np.asarray(scene_cloud, float)
    model = np.asarray(model_cloud, float)
    if S.ndim != 2 or S.shape[1] != 3 or S.shape[0] < 1:
        raise ValueError(f"`scene_cloud` must have shape (N, 3) with N >= 1; received {S.shape}")
    if model.ndim != 2 or model.shape[1] != 3 or model.shape[0] < 1:
        raise ValueError("`model_cloud` must have shape (M, 3) with M >= 1; "
                         f"received {model.shape}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError("`rng` must be a numpy.random.Generator (it draws the model subset); "
                        f"received {type(rng).__name__}")
    if not isinstance(subset_size, (int, np.integer)) or not 1 <= subset_size <= model.shape[0]:
        raise ValueError(f"`subset_size` must be an int in [1, {model.shape[0]}] (model points); "
                         f"received {subset_size!r}")
    if not np.isfinite(d_max) or d_max <= 0.0:
        raise ValueError(f"`d_max` must be positive and finite; received {d_max!r}")
    if not table_radius > 0.0:
        raise ValueError(f"`table_radius` must be positive; received {table_radius!r}")
    if outlier_cost not in OUTLIER_COSTS:
        raise ValueError(f"`outlier_cost` must be one of {OUTLIER_COSTS}; "
                         f"received {outlier_cost!r}")
    if rotation_bound is not None and not 0.0 < rotation_bound < 2 * np.pi / np.sqrt(3):
        raise ValueError("`rotation_bound` must be in (0, 2 pi / sqrt(3)) so that |r| < 2 pi "
                         f"on the box, or None; received {rotation_bound!r}")
    if X_WO_true is not None:
        X_WO_true = np.asarray(X_WO_true, float)
        if X_WO_true.shape != (4, 4):
            raise ValueError(f"`X_WO_true` must be a 4x4 transform; received {X_WO_true.shape}")
    if position_box is None:
        low = np.array([-table_radius, -table_radius, table_height])
        high = np.array([table_radius, table_radius, table_height + 0.25])
    else:
        low, high = (np.asarray(v, float) for v in position_box)
        if low.shape != (3,) or high.shape != (3,) or np.any(low > high):
            raise ValueError("`position_box` must be (low, high) with 3 entries each and "
                             f"low <= high; received {low}, {high}")

    from drake_svgd import evaluators

    if not capture_margin >= 0.0:
        raise ValueError(f"`capture_margin` must be >= 0; received {capture_margin!r}")
    capture_cloud = S[S[:, 2] > table_height + capture_margin]
    if capture_cloud.shape[0] < 1:
        raise ValueError(f"no scene point lies more than capture_margin={capture_margin} above "
                         f"the table top z={table_height}: nothing for the capture cost")
    kdtree = nearest_neighbours(S)
    stage = _CostStage({"paper": kdtree, "capture": nearest_neighbours(capture_cloud),
                        "model": nearest_neighbours(model)})
    subset = _Subset(model, int(subset_size), rng, object_cloud=capture_cloud)

    def cost_batch(Z: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        if stage.name == "capture":
            return capture_cost_batch(Z, stage.trees["capture"], capture_cloud, subset.points,
                                      stage.trees["model"], model, subset.object_points, workers)
        return icp_cost_batch(Z, kdtree, S, subset.points, d_max, outlier_cost, workers)

    prog = MathematicalProgram()
    p = prog.NewContinuousVariables(3, "p_WO")
    r = prog.NewContinuousVariables(3, "r_WO")
    variables = np.concatenate([p, r])
    bindings = {"icp_cost": evaluators.AddVectorizedCost(
        prog, cost_batch, variables, description="stein_icp_cost")}
    upright = None
    if constrained:
        bindings["above_table"] = prog.AddBoundingBoxConstraint(table_height, np.inf, p[2])
        bindings["above_table"].evaluator().set_description("above_table")
        bindings["on_table"] = prog.AddQuadraticConstraint(
            2.0 * np.eye(2), np.zeros(2), -np.inf, table_radius**2, p[:2])
        bindings["on_table"].evaluator().set_description("on_table")
        upright = upright_residual_batch
        bindings["upright"] = evaluators.AddVectorizedConstraint(
            prog, upright_residual_batch, np.zeros(2), np.zeros(2), r, description="upright")
        if rotation_bound is not None:
            bindings["rotation_box"] = prog.AddBoundingBoxConstraint(
                -rotation_bound, rotation_bound, r)
            bindings["rotation_box"].evaluator().set_description("rotation_box")

    return PoseProblem(
        prog=prog, variables=variables, scene_cloud=S, model_cloud=model, kdtree=kdtree,
        subset_size=int(subset_size), d_max=float(d_max), table_height=float(table_height),
        table_radius=float(table_radius), constrained=bool(constrained),
        outlier_cost=outlier_cost, cost_batch=cost_batch, upright_batch=upright,
        resample_subset=subset.resample, bindings=bindings, position_low=low,
        position_high=high, X_WO_true=X_WO_true, capture_cloud=capture_cloud,
        rotation_bound=(float(rotation_bound) if constrained and rotation_bound is not None
                        else None),
        _subset=subset, _stage=stage)
