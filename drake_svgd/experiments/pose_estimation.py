"""The paper's state-estimation experiment (Sec. V-C): constrained Stein ICP on a rendered view.

A can stands on a round table; Drake renders a partial-view depth cloud of the scene
(:func:`drake_svgd.problems.pose_estimation.render_scene_cloud`) and the program over the
can's pose ``x = [p_WO, r]`` carries the ICP cost and, when constrained, the table
constraints (above the table, on the table, upright). Every case samples
``p(x) ∝ exp(-alpha f(x))`` with the Q method, the SE(3) kernel and a fresh model subset
before every gradient step (``SvgdOptions.before_step``):

========================  ===========  ==================  ================================
case                      constraints  formulation         initial rotations
========================  ===========  ==================  ================================
``constrained_qp``        yes          quadratic penalty   axis-angle uniform in |r| <= pi
``constrained_al``        yes          augmented Lagr.     axis-angle uniform in |r| <= pi
``unconstrained_icp``     no           (none)              Stein ICP's Euler ranges
``unconstrained_broad``   no           (none)              axis-angle uniform in |r| <= pi
========================  ===========  ==================  ================================

Choices the paper leaves open, and why:

* ``outlier_cost="d_max"`` (a model point farther than ``d_max`` costs ``d_max``, not 0).
  The gradient is the same either way, so the particles move identically; but with the
  paper's 0 the density is largest in empty space, and every number read off ``f`` (the
  costs in the result, a best particle) would favour poses that see nothing.
* ``alpha = 1000``. The true pose costs ~0.013 and moving the can 1 cm sideways adds
  ~0.004 (measured, mean over subsets), so ``alpha = 1000`` makes that offset ``e^-4``
  less likely: a distribution of a few millimetres in x, y, as a 1 mm-noise depth view
  warrants. Lifting the can by the model's 6 mm height mismatch changes f by less than the
  subset noise (std ~0.0012), which is what leaves z two modes.
* The step rule: :class:`AnnealedAdam` (:func:`make_step_rule`). The objective changes
  every step, so a line search would compare different functions; Adam scales the noisy
  Stein direction. A constant rate keeps every particle jittering by about the rate
  (measured: tilt ~1e-3 rad at rate 1e-2), so the rate is annealed geometrically (the
  stochastic-approximation schedule) down to 1e-7. Adam's second moment is one number per
  particle, not per coordinate: per-coordinate Adam concentrated the yaw (see
  :func:`make_step_rule`). ``step_rule="adam"`` and ``"fixed"`` remain selectable; a fixed
  step must stay below ``1 / (2 c)`` of the growing penalty c, so it either crawls early
  or diverges late (measured: step 1e-5 became unstable at c = 2.6e5).
* The SE(3) kernel's ``translation_weight = 1e4`` (1 cm counts like 1 rad). The final
  distribution is millimetres wide in position but spans all yaws; with the kernel's default
  weight (100) the median bandwidth is set by the yaw spread alone, the position kernel is
  ~7 cm wide and the position repulsion too weak to keep a spread.
* Initial positions: uniform within +-10 cm of the true x, y and 10 cm above the table
  (:func:`default_position_box`, the cost's capture range); initial rotations as the paper.
* The penalty schedule: x4 every 15 steps up to 1e8 (:func:`make_options`).

Wall time per gradient step is split into the nearest-neighbour queries (a timing subclass
of the cKDTree the cost uses), the kernel (a timing wrapper) and the rest.
"""
from __future__ import annotations

import json
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

from ..options import SvgdOptions
from ..stein.se3_kernel import SE3Kernel, rotation_from_axis_angle
from ..stein.step_size import Adam
from .figures import save_figure

__all__ = ["PoseCase", "DEFAULT_CASES", "PAPER_CLAIMS", "AnnealedAdam", "make_step_rule",
           "default_position_box", "make_options", "TimedKernel",
           "TimedKDTree", "PoseRow", "PoseReport", "run_pose_estimation", "count_modes",
           "kde_mode", "yaw_uniformity", "format_table", "plot_pose_estimation",
           "add_arguments", "run_cli"]


@dataclass(frozen=True)
class PoseCase:
    """One run: with or without the table constraints, a formulation, an initial draw."""

    name: str
    constrained: bool
    formulation: str
    initial: str          # "broad" or "stein_icp" (PoseProblem.initial_particles kinds)
    description: str


DEFAULT_CASES: Tuple[PoseCase, ...] = (
    PoseCase("constrained_qp", True, "quadratic_penalty", "broad",
             "Q + quadratic penalty, broad start (the paper's Fig. ICP_with_constraints)"),
    PoseCase("constrained_al", True, "augmented_lagrangian", "broad",
             "Q + augmented Lagrangian, broad start"),
    PoseCase("unconstrained_icp", False, "quadratic_penalty", "stein_icp",
             "no constraints, Stein ICP's start (the paper's Fig. ICP_without_constraints)"),
    PoseCase("unconstrained_broad", False, "quadratic_penalty", "broad",
             "no constraints, broad start"),
)
CASES_BY_NAME = {c.name: c for c in DEFAULT_CASES}

#: The paper's description of its results (Sec. V-C), beside which we print ours.
PAPER_CLAIMS = {
    "x, y": "unimodal",
    "z": "bimodal (model/measurement size mismatch: top vs bottom aligned)",
    "rotation about z": "wide, almost uniform (symmetric object)",
    "tilt": "exactly zero for all particles (constraint)",
    "without constraints": "constraints allow a much wider range of initial orientations "
                           "and still converge near the true position",
}
TILT_TOLERANCE = 1e-6


# --------------------------------------------------------------------------- step rule
def AnnealedAdam(**parameters) -> Adam:
    """The core's Adam with its rate schedule (it grew out of this experiment), with a
    smaller eps (1e-12) so the first step is exactly rate * sign even for tiny directions."""
    parameters.setdefault("eps", 1e-12)
    return Adam(**parameters)


# --------------------------------------------------------------------------- timing
class TimedKernel:
    """Wrap a kernel and add up the time spent in it (``seconds``, ``calls``)."""

    def __init__(self, kernel):
        self.kernel = kernel
        self.seconds = 0.0
        self.calls = 0

    def __call__(self, X: np.ndarray):
        start = time.perf_counter()
        out = self.kernel(X)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out


class TimedKDTree(cKDTree):
    """cKDTree that adds up the time and number of points of its ``query`` calls."""

    def __init__(self, data, *args, **kwargs):
        super().__init__(data, *args, **kwargs)
        self.seconds = 0.0
        self.calls = 0
        self.points = 0

    def query(self, x, *args, **kwargs):
        start = time.perf_counter()
        out = super().query(x, *args, **kwargs)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        self.points += int(np.asarray(x).size // 3)
        return out


@contextmanager
def _timed_kdtree():
    """Make ``make_pose_problem`` build its tree as a :class:`TimedKDTree`.

    The problem builder creates its cKDTree internally (``cKDTree(S)``); swapping the name
    for the duration of the build is the one way to time the queries inside the cost
    without changing the builder. The tree is the builder's and behaves identically.
    """
    from ..problems import pose_estimation as module
    original = module.cKDTree
    module.cKDTree = TimedKDTree
    try:
        yield
    finally:
        module.cKDTree = original


# --------------------------------------------------------------------------- statistics
def _kde(values: np.ndarray):
    """scipy gaussian_kde, or None when the values are (numerically) all equal."""
    from scipy.stats import gaussian_kde
    values = np.asarray(values, float)
    if values.size < 2 or np.std(values) <= 1e-12 * max(1.0, np.max(np.abs(values))):
        return None
    return gaussian_kde(values)


def count_modes(values: np.ndarray, prominence: float = 0.1, grid: int = 512) -> int:
    """Number of local maxima of the univariate KDE higher than ``prominence`` times its
    peak and separated from a higher neighbour maximum by a dip of at least that fraction.

    All-equal values (e.g. the tilt components on the constraint) count as one mode.
    """
    kde = _kde(values)
    if kde is None:
        return 1
    lo, hi = np.min(values), np.max(values)
    pad = 0.1 * (hi - lo)
    xs = np.linspace(lo - pad, hi + pad, grid)
    y = kde(xs)
    peaks = [i for i in range(1, grid - 1) if y[i] >= y[i - 1] and y[i] > y[i + 1]]
    peaks = [i for i in peaks if y[i] >= prominence * y.max()]
    # Keep a peak only if the dip towards every kept neighbour is deep enough.
    kept: List[int] = []
    for i in peaks:
        if kept and y[kept[-1]:i + 1].min() > (1 - prominence) * min(y[kept[-1]], y[i]):
            if y[i] > y[kept[-1]]:
                kept[-1] = i
            continue
        kept.append(i)
    return max(1, len(kept))


def kde_mode(points: np.ndarray) -> np.ndarray:
    """The particle with the highest Gaussian-KDE density (the distribution's mode), (d,).

    Coordinates that do not vary are left out of the KDE (its covariance would be
    singular); with a single varying coordinate this is the 1D KDE's argmax.
    """
    from scipy.stats import gaussian_kde
    P = np.asarray(points, float)
    spread = P.std(axis=0)
    varying = spread > 1e-12 * np.maximum(1.0, np.abs(P).max(axis=0))
    if P.shape[0] < 3 or not varying.any():
        return P.mean(axis=0)
    Q = P[:, varying]
    try:
        density = gaussian_kde(Q.T)(Q.T)
    except np.linalg.LinAlgError:
        density = np.prod([gaussian_kde(q)(q) for q in Q.T], axis=0)
    return P[int(np.argmax(density))].copy()


def yaw_uniformity(yaw: np.ndarray, bins: int = 8) -> Tuple[float, float]:
    """Circular resultant length ``|mean exp(i yaw)|`` (0 for uniform; ~sqrt(pi / 4n) for
    n uniform samples) and the fullest of ``bins`` equal yaw sectors over the expected count."""
    yaw = np.asarray(yaw, float)
    resultant = float(np.abs(np.mean(np.exp(1j * yaw))))
    counts, _ = np.histogram(np.mod(yaw, 2 * np.pi), bins=bins, range=(0, 2 * np.pi))
    return resultant, float(counts.max() / (yaw.size / bins))


# --------------------------------------------------------------------------- report
@dataclass
class PoseRow:
    case: str
    description: str
    constrained: bool
    formulation: str
    initial: str
    num_particles: int
    gradient_steps: int
    outer_iterations: int
    status: str
    feasible_fraction: float
    max_violation: float
    max_tilt_component: float       # max |r_x|, |r_y| over particles (axis-angle)
    max_tilt_angle: float           # max angle of the can's axis from vertical (rad)
    tilt_exact_fraction: float      # share of particles with tilt angle <= 1e-6
    below_table_fraction: float     # share with the base below the table top by > 1e-6
    mode_position_error: List[float]
    mode_position_error_norm: float
    mean_position_error: List[float]
    mean_position_error_norm: float
    median_position_error: float    # median over particles of |p - p_true|
    within_2cm_fraction: float
    modes_x: int
    modes_y: int
    modes_z: int
    z_mode_values: List[float]      # z - z_true at the z KDE's peaks (m)
    yaw_resultant: float
    yaw_max_sector_ratio: float
    wall_time: float
    seconds_per_step: float
    nn_seconds_per_step: float
    kernel_seconds_per_step: float
    rest_seconds_per_step: float
    nn_points_per_step: float


@dataclass
class PoseReport:
    num_particles: int
    alpha: float
    subset_size: int
    max_steps: int
    d_max: float
    translation_weight: float
    seed: int
    scene_points: int
    render_seconds: float
    p_WO_true: List[float]
    rows: List[PoseRow]
    particles: Dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    initial_particles: Dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    scene_cloud: Optional[np.ndarray] = field(repr=False, default=None)
    figures: Dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict:
        out = {k: v for k, v in asdict(self).items()
               if k not in ("particles", "initial_particles", "scene_cloud", "rows")}
        out["rows"] = [asdict(r) for r in self.rows]
        out["particles"] = {k: v.tolist() for k, v in self.particles.items()}
        out["paper_claims"] = PAPER_CLAIMS
        return out


def _z_peaks(z: np.ndarray, grid: int = 512) -> List[float]:
    kde = _kde(z)
    if kde is None:
        return [float(z[0])]
    pad = 0.1 * (z.max() - z.min())
    xs = np.linspace(z.min() - pad, z.max() + pad, grid)
    y = kde(xs)
    idx = [i for i in range(1, grid - 1) if y[i] >= y[i - 1] and y[i] > y[i + 1]
           and y[i] >= 0.1 * y.max()]
    return [float(xs[i]) for i in idx]


def _row(case: PoseCase, problem, result, wall, kernel: TimedKernel, tree: TimedKDTree,
         tree_before: Tuple[float, int]) -> PoseRow:
    P = result.particles
    p_true = problem.X_WO_true[:3, 3]
    errors = problem.pose_errors(P)
    tilt = problem.tilt(P)
    mode = kde_mode(P[:, :3])
    mean = P[:, :3].mean(axis=0)
    yaw_r, yaw_sector = yaw_uniformity(problem.yaw(P))
    steps = max(result.num_gradient_steps, 1)
    nn = tree.seconds - tree_before[0]
    points = tree.points - tree_before[1]
    rest = wall - nn - kernel.seconds
    return PoseRow(
        case=case.name, description=case.description, constrained=case.constrained,
        formulation=case.formulation if case.constrained else "-", initial=case.initial,
        num_particles=P.shape[0], gradient_steps=result.num_gradient_steps,
        outer_iterations=result.num_outer_iterations, status=result.status.value,
        feasible_fraction=float(result.feasible.mean()),
        max_violation=float(result.violations.max(initial=0.0)),
        max_tilt_component=float(np.abs(P[:, 3:5]).max()),
        max_tilt_angle=float(tilt.max()),
        tilt_exact_fraction=float(np.mean(tilt <= TILT_TOLERANCE)),
        below_table_fraction=float(np.mean(P[:, 2] < problem.table_height - 1e-6)),
        mode_position_error=(mode - p_true).tolist(),
        mode_position_error_norm=float(np.linalg.norm(mode - p_true)),
        mean_position_error=(mean - p_true).tolist(),
        mean_position_error_norm=float(np.linalg.norm(mean - p_true)),
        median_position_error=float(np.median(errors.position_norm)),
        within_2cm_fraction=float(np.mean(errors.position_norm < 0.02)),
        modes_x=count_modes(P[:, 0]), modes_y=count_modes(P[:, 1]), modes_z=count_modes(P[:, 2]),
        z_mode_values=[z - float(p_true[2]) for z in _z_peaks(P[:, 2])],
        yaw_resultant=yaw_r, yaw_max_sector_ratio=yaw_sector, wall_time=wall,
        seconds_per_step=wall / steps, nn_seconds_per_step=nn / steps,
        kernel_seconds_per_step=kernel.seconds / steps, rest_seconds_per_step=rest / steps,
        nn_points_per_step=points / steps)


#: Adam's preconditioner (positions in m, rotations in rad): the Stein direction's position
#: part is ~10x its rotation part at alpha = 1e3, and a tilt of up to pi must be removed
#: within the run while positions move by centimetres.
ADAM_SCALE = (0.5, 0.5, 0.5, 3.0, 3.0, 3.0)


def make_step_rule(max_steps: int, step_size: float = 1e-2,
                   final_step_size: float = 1e-7) -> AnnealedAdam:
    """The experiment's step rule: rate held for 40 % of the budget, annealed to 90 %.

    Per-particle normalisation (one second moment per particle, not per coordinate): with
    per-coordinate Adam every coordinate moves by about the rate whatever its share of the
    direction, so small systematic yaw components of the penalty's pull are blown up to
    full steps; measured at 60 particles, the yaw's resultant length went from 0.18 at the
    start to 0.57 (concentrated), against 0.13 (uniform) with one norm per particle.
    """
    anneal_start = int(0.4 * max_steps)
    return AnnealedAdam(step_size=step_size, final_step_size=final_step_size,
                        anneal_start=anneal_start,
                        anneal_steps=max(1, int(0.9 * max_steps) - anneal_start),
                        scale=ADAM_SCALE, normalisation="particle")


def default_position_box(p_WO: Sequence[float], table_height: float,
                         half_width: float = 0.1) -> Tuple[np.ndarray, np.ndarray]:
    """Initial positions: +-``half_width`` around the true x, y; z from the table top up.

    The ICP cost sees a scene point only within ``d_max`` (5 cm) of a model point, so a can
    placed more than ~d_max + its radius from the real one feels only the table top, which
    pulls down but not sideways. The box is the capture range of the cost, like the initial
    guess an ICP is given; the table-wide box of ``make_pose_problem`` leaves most particles
    on empty table (measured: 55 % within 2 cm after 400 steps at 100 particles).
    """
    p = np.asarray(p_WO, float)
    return (np.array([p[0] - half_width, p[1] - half_width, table_height]),
            np.array([p[0] + half_width, p[1] + half_width, table_height + half_width]))


#: Penalty caps (x4 per outer iteration from 1). The quadratic penalty needs c ~ 1e8 for an
#: offset s / 2c below 1e-6. The augmented Lagrangian gets the same cap: measured at 60
#: particles, 240 steps, 15 steps per outer iteration, caps 1e4 and 1e2 left tilts of
#: 7e-2 and 0.5 rad (its multipliers integrate the stochastic jitter of h, 2 c h per
#: update), 1e8 left 4e-2.
MAX_PENALTY = {"quadratic_penalty": 1e8, "augmented_lagrangian": 1e8}


def make_options(problem, subset_rng: np.random.Generator, *, formulation: str, max_steps: int,
                 alpha: float = 1000.0, translation_weight: float = 1e4,
                 inner_max_steps: int = 15, step_rule=None, kernel=None, seed: int = 0,
                 max_penalty: Optional[float] = None, verbose: bool = False) -> SvgdOptions:
    """SvgdOptions of the experiment: Q method, SE(3) kernel, a fresh subset every step.

    ``inner_max_steps = 15``: the stochastic inner loop rarely meets the displacement test,
    so the penalty grows by 4 every 15 steps and reaches its cap 1e8 (so the quadratic
    penalty's offset ``s / 2c`` is below 1e-6) after 200 steps. Not scaled with the budget:
    a particle needs ~100 steps at the full rate to remove a tilt of up to pi, and a faster
    penalty growth takes Adam's per-particle normalisation from the position part (measured
    at 30 particles and 240 steps: 7 steps per outer iteration left tilts of 2e-3 and a
    median position error of 62 mm; 15 gave 4e-7 and 21 mm at 60 particles).
    """
    return SvgdOptions(
        alpha=alpha, seed=seed, method="Q", formulation=formulation,
        formulation_parameters={"initial_penalty": 1.0, "penalty_growth": 4.0,
                                "max_penalty": (MAX_PENALTY[formulation] if max_penalty is None
                                                else max_penalty)},
        kernel=kernel if kernel is not None else SE3Kernel(translation_weight=translation_weight),
        step_rule=step_rule if step_rule is not None else make_step_rule(max_steps),
        max_steps=int(max_steps), max_outer_iterations=10_000,
        inner_max_steps=int(inner_max_steps),
        before_step=lambda _step: problem.resample_subset(subset_rng), verbose=verbose)


def run_pose_estimation(num_particles: int = 300, max_steps: int = 500, alpha: float = 1000.0,
                        subset_size: int = 100, seed: int = 0, d_max: float = 0.05,
                        translation_weight: float = 1e4, step_size: float = 1e-2,
                        final_step_size: float = 1e-7, inner_max_steps: int = 15,
                        position_half_width: float = 0.1,
                        cases: Sequence[PoseCase] = DEFAULT_CASES,
                        model_points: int = 2000,
                        out_dir: Optional[str] = "results/pose_estimation",
                        make_figure: bool = True, verbose: bool = False,
                        log=print) -> PoseReport:
    """Render the scene once, then run every case from the same seeds and score it.

    The rate of :class:`AnnealedAdam` falls from ``step_size`` to ``final_step_size``
    between 40 % and 90 % of ``max_steps`` (:func:`make_step_rule`). Initial positions are
    uniform in :func:`default_position_box`. Every case draws its initial particles and its model subsets from generators seeded by
    ``seed``, so the constrained and unconstrained runs see the same subsets.
    """
    from ..problems.pose_estimation import (make_pose_problem, render_scene_cloud,
                                            sample_model_cloud)
    from ..solver import SvgdSolver

    if not isinstance(num_particles, (int, np.integer)) or num_particles < 2:
        raise ValueError(f"`num_particles` must be an int >= 2; received {num_particles!r}")
    if not isinstance(max_steps, (int, np.integer)) or max_steps < 2:
        raise ValueError(f"`max_steps` must be an int >= 2; received {max_steps!r}")
    if not cases:
        raise ValueError("`cases` must name at least one case")
    start_all = time.perf_counter()
    scene, metadata = render_scene_cloud(seed)
    model = sample_model_cloud(model_points, np.random.default_rng(seed + 1))
    from ..problems.pose_estimation import TABLE_HEIGHT
    position_box = default_position_box(metadata.p_WO, TABLE_HEIGHT, position_half_width)
    rows: List[PoseRow] = []
    report = PoseReport(num_particles=int(num_particles), alpha=float(alpha),
                        subset_size=int(subset_size), max_steps=int(max_steps),
                        d_max=float(d_max), translation_weight=float(translation_weight),
                        seed=int(seed), scene_points=int(scene.shape[0]),
                        render_seconds=time.perf_counter() - start_all,
                        p_WO_true=metadata.p_WO.tolist(), rows=rows, scene_cloud=scene)
    for case in cases:
        subset_rng = np.random.default_rng(seed + 2)
        with _timed_kdtree():
            problem = make_pose_problem(scene, model, subset_size=subset_size, d_max=d_max,
                                        rng=subset_rng, constrained=case.constrained,
                                        outlier_cost="d_max", X_WO_true=metadata.X_WO,
                                        position_box=position_box)
        tree = problem.kdtree
        X0 = problem.initial_particles(int(num_particles), np.random.default_rng(seed + 3),
                                       kind=case.initial)
        kernel = TimedKernel(SE3Kernel(translation_weight=translation_weight))
        options = make_options(problem, subset_rng, formulation=case.formulation,
                               max_steps=max_steps, alpha=alpha, inner_max_steps=inner_max_steps,
                               step_rule=make_step_rule(max_steps, step_size, final_step_size),
                               kernel=kernel, seed=seed, verbose=verbose)
        before = (tree.seconds, tree.points)
        start = time.perf_counter()
        result = SvgdSolver().Solve(problem.prog, X0, options)
        wall = time.perf_counter() - start
        row = _row(case, problem, result, wall, kernel, tree, before)
        rows.append(row)
        report.particles[case.name] = result.particles
        report.initial_particles[case.name] = X0
        if log is not None:
            log(f"  {case.name:20s} mode err {1e3 * row.mode_position_error_norm:6.1f} mm, "
                f"mean err {1e3 * row.mean_position_error_norm:6.1f} mm, max tilt "
                f"{row.max_tilt_angle:.1e}, feasible {row.feasible_fraction:.2f}, "
                f"{row.gradient_steps} steps, {wall:.0f} s")
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if make_figure:
            for case in cases:
                report.figures[case.name] = str(plot_pose_estimation(
                    report, case.name, out / f"pose_estimation_{case.name}.png"))
            report.figures["scene"] = str(plot_scene(report, out / "scene_cloud.png"))
        (out / "pose_estimation.json").write_text(json.dumps(report.to_json(), indent=2))
        (out / "pose_estimation.md").write_text(format_table(report))
    return report


# --------------------------------------------------------------------------- table
def format_table(report: PoseReport) -> str:
    """Markdown: per case the pose errors, the constraint numbers, the marginals, the time."""
    lines = [
        f"Constrained Stein ICP (paper Sec. V-C): {report.num_particles} particles, "
        f"alpha = {report.alpha:g}, {report.subset_size} model points per step (a fresh "
        f"subset every step), d_max = {report.d_max:g} m (outliers cost d_max), SE(3) kernel "
        f"translation weight {report.translation_weight:g}, <= {report.max_steps} steps, "
        f"Q method, annealed Adam. Scene: {report.scene_points} points rendered by Drake; "
        f"true p_WO = ({', '.join(f'{v:.3f}' for v in report.p_WO_true)}).",
        "",
        "| case | start | mode err [mm] (x, y, z) | mean err [mm] (x, y, z) | median err [mm] "
        "| < 2 cm | max tilt [rad] | tilt <= 1e-6 | below table | feasible | modes x/y/z "
        "| z peaks - z_true [mm] | yaw R | steps | s/step (NN, kernel, rest) | status |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report.rows:
        mode = ", ".join(f"{1e3 * v:.1f}" for v in r.mode_position_error)
        mean = ", ".join(f"{1e3 * v:.1f}" for v in r.mean_position_error)
        peaks = ", ".join(f"{1e3 * v:.1f}" for v in r.z_mode_values)
        name = r.case if not r.constrained else f"{r.case} ({r.formulation})"
        lines.append(
            f"| {name} | {r.initial} | {1e3 * r.mode_position_error_norm:.1f} ({mode}) | "
            f"{1e3 * r.mean_position_error_norm:.1f} ({mean}) | "
            f"{1e3 * r.median_position_error:.1f} | {r.within_2cm_fraction:.2f} | "
            f"{r.max_tilt_angle:.1e} | {r.tilt_exact_fraction:.2f} | "
            f"{r.below_table_fraction:.2f} | {r.feasible_fraction:.2f} | "
            f"{r.modes_x}/{r.modes_y}/{r.modes_z} | {peaks} | {r.yaw_resultant:.2f} | "
            f"{r.gradient_steps} | {r.seconds_per_step:.3f} ({r.nn_seconds_per_step:.3f}, "
            f"{r.kernel_seconds_per_step:.3f}, {r.rest_seconds_per_step:.3f}) | {r.status} |")
    n = report.num_particles
    lines += [
        "",
        f"yaw R = |mean exp(i yaw)|: 0 for a uniform yaw; n = {n} uniform samples give about "
        f"{np.sqrt(np.pi / (4 * n)):.2f}. Modes: local maxima of the univariate KDE above 10 % "
        "of its peak. NN = nearest-neighbour queries of the ICP cost (all evaluations, "
        f"{report.rows[0].nn_points_per_step:.0f} points per step), kernel = SE(3) kernel.",
        "",
        "Paper (Sec. V-C): " + "; ".join(f"{k}: {v}" for k, v in PAPER_CLAIMS.items()) + ".",
    ]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- figures
def _outline_points(X: np.ndarray, radius: float, height: float, num: int = 24) -> np.ndarray:
    """Each pose's can outline (bottom circle, top circle, 4 side lines) in the world,
    as (n, segments, 2 points, 3)."""
    phi = np.linspace(0, 2 * np.pi, num + 1)
    ring = np.column_stack([radius * np.cos(phi), radius * np.sin(phi), np.zeros_like(phi)])
    bottom, top = ring, ring + [0, 0, height]
    segments = [np.stack([bottom[:-1], bottom[1:]], axis=1),
                np.stack([top[:-1], top[1:]], axis=1),
                np.stack([bottom[::num // 4][:4], top[::num // 4][:4]], axis=1)]
    local = np.concatenate(segments, axis=0)               # (S, 2, 3)
    R = rotation_from_axis_angle(X[:, 3:])
    return np.einsum("kab,spb->kspa", R, local) + X[:, None, None, :3]


def plot_pose_estimation(report: PoseReport, case: str, path) -> Path:
    """Paper-style figure: the rendered cloud with every particle's can outline (top and
    side views), and univariate KDEs of x, y, z and the axis-angle components."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from ..problems.pose_estimation import CAN_HEIGHT, CAN_RADIUS, TABLE_RADIUS

    if case not in report.particles:
        raise ValueError(f"no particles for case {case!r}; have {sorted(report.particles)}")
    P = report.particles[case]
    row = next(r for r in report.rows if r.case == case)
    S = report.scene_cloud
    p_true = np.asarray(report.p_WO_true)
    fig = plt.figure(figsize=(13, 8))
    grid = fig.add_gridspec(2, 6, height_ratios=[1.25, 1.0])
    top = fig.add_subplot(grid[0, :3])
    side = fig.add_subplot(grid[0, 3:])
    outlines = _outline_points(P, CAN_RADIUS * 1.03, CAN_HEIGHT * 0.95)
    stride = max(1, S.shape[0] // 15000)
    Ss = S[::stride]
    top.scatter(Ss[:, 0], Ss[:, 1], s=0.3, c=Ss[:, 2], cmap="Blues_r", alpha=0.6)
    circle = np.linspace(0, 2 * np.pi, 200)
    top.plot(TABLE_RADIUS * np.cos(circle), TABLE_RADIUS * np.sin(circle), "b-", lw=0.8)
    top.add_collection(LineCollection(outlines[..., :2].reshape(-1, 2, 2), colors="tab:red",
                                      linewidths=0.3, alpha=0.25))
    top.plot(*p_true[:2], "k+", ms=10)
    top.set_aspect("equal")
    top.set_xlim(-TABLE_RADIUS - 0.02, TABLE_RADIUS + 0.02)
    top.set_ylim(-TABLE_RADIUS - 0.02, TABLE_RADIUS + 0.02)
    top.set_title(f"{case}: top view, cloud (shadow = empty stripe) and {P.shape[0]} particle "
                  "outlines", fontsize=8)
    near = np.hypot(Ss[:, 0] - p_true[0], Ss[:, 1] - p_true[1]) < 0.15
    side.scatter(Ss[near, 0], Ss[near, 2], s=0.5, c="tab:blue", alpha=0.5)
    side.add_collection(LineCollection(outlines[..., [0, 2]].reshape(-1, 2, 2),
                                       colors="tab:red", linewidths=0.3, alpha=0.25))
    side.set_aspect("equal")
    zmin = min(p_true[2] - 0.05, float(P[:, 2].min()) - 0.02)
    side.set_xlim(p_true[0] - 0.15, p_true[0] + 0.15)
    side.set_ylim(zmin, max(p_true[2] + 0.2, float(P[:, 2].max()) + CAN_HEIGHT + 0.02))
    side.set_title("side view (x-z) near the can", fontsize=8)
    for ax in (top, side):
        ax.tick_params(labelsize=6)
    labels = [("x - x_true [mm]", 1e3 * (P[:, 0] - p_true[0])),
              ("y - y_true [mm]", 1e3 * (P[:, 1] - p_true[1])),
              ("z - z_true [mm]", 1e3 * (P[:, 2] - p_true[2])),
              ("r_x (tilt) [rad]", P[:, 3]), ("r_y (tilt) [rad]", P[:, 4]),
              ("r_z [rad]", P[:, 5])]
    for j, (label, values) in enumerate(labels):
        ax = fig.add_subplot(grid[1, j])
        kde = _kde(values)
        if kde is None:
            ax.axvline(values[0], color="tab:red")
            ax.set_title(f"all = {values[0]:.1e}", fontsize=7)
        else:
            lo, hi = values.min(), values.max()
            pad = 0.15 * (hi - lo)
            xs = np.linspace(lo - pad, hi + pad, 400)
            ax.plot(xs, kde(xs), color="tab:red")
            ax.set_title(f"max |.| = {np.abs(values).max():.1e}" if j in (3, 4) else "",
                         fontsize=7)
        ax.set_xlabel(label, fontsize=7)
        ax.set_yticks([])
        ax.tick_params(labelsize=6)
    fig.suptitle(f"{row.description}: mode error {1e3 * row.mode_position_error_norm:.1f} mm, "
                 f"mean error {1e3 * row.mean_position_error_norm:.1f} mm, "
                 f"max tilt {row.max_tilt_angle:.1e} rad (univariate KDEs below)", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path, dpi=90)


def plot_scene(report: PoseReport, path) -> Path:
    """The rendered cloud alone, in 3D (the input of every case)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    S = report.scene_cloud
    stride = max(1, S.shape[0] // 20000)
    Ss = S[::stride]
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.scatter(Ss[:, 0], Ss[:, 1], Ss[:, 2], s=0.2, c=Ss[:, 2], cmap="viridis")
    ax.set_title(f"rendered partial view: {S.shape[0]} points", fontsize=9)
    ax.set_box_aspect((1, 1, 0.4))
    return save_figure(fig, path, dpi=90)


# --------------------------------------------------------------------------- CLI
def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="60 particles, 240 steps per case (full: 300, 500)")
    parser.add_argument("--num-particles", type=int, default=None)
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--alpha", type=float, default=1000.0)
    parser.add_argument("--subset-size", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cases", nargs="+", default=[c.name for c in DEFAULT_CASES],
                        choices=[c.name for c in DEFAULT_CASES])
    parser.add_argument("--out", default="results/pose_estimation")
    parser.add_argument("--verbose", action="store_true", help="progress bars")


def run_cli(args) -> int:
    n = args.num_particles or (60 if args.quick else 300)
    steps = args.max_steps or (240 if args.quick else 500)
    cases = [CASES_BY_NAME[name] for name in args.cases]
    print(f"drake-svgd icp: {n} particles, alpha {args.alpha:g}, {steps} gradient steps per "
          f"case, cases {', '.join(c.name for c in cases)}")
    start = time.perf_counter()
    report = run_pose_estimation(num_particles=n, max_steps=steps, alpha=args.alpha,
                                 subset_size=args.subset_size, seed=args.seed, cases=cases,
                                 out_dir=args.out, verbose=args.verbose)
    print()
    print(format_table(report))
    for name, figure in report.figures.items():
        print(f"figure {name}: {figure}")
    print(f"table: {args.out}/pose_estimation.md, json: {args.out}/pose_estimation.json\n"
          f"total {time.perf_counter() - start:.0f} s")
    return 0
