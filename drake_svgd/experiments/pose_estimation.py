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
* ``alpha = 1000``: a 1 cm sideways offset of the can then costs a few e-folds of density,
  so the distribution is millimetres wide in x, y, as a 1 mm-noise depth view warrants
  (docs/measurements.md gives the cost increments). In z it stays broad: at the true x, y
  the density peaks with the model's top on the can's top and decays slowly down to the
  table top, where the bound cuts it off.
* The step rule: the core's :class:`Adam` with ``normalisation="block"``
  (:func:`annealed_block_adam`). The objective changes every step, so a line search would
  compare different functions; Adam scales the noisy Stein direction. A constant rate
  keeps every particle jittering by about the rate, so the rate is annealed geometrically
  (the stochastic-approximation schedule) down to 1e-7. Adam's second moment is one number
  per particle and block (position, rotation), not per coordinate (that concentrates the
  yaw) nor per particle (the growing upright penalty takes the whole step and freezes the
  positions). ``step_rule="adam"`` and ``"fixed"`` remain selectable; a fixed step must stay
  below ``1 / (2 c)`` of the growing penalty c, so it either crawls early or diverges late.
* The SE(3) kernel's ``translation_weight = 1e4`` (1 cm counts like 1 rad). The final
  distribution is millimetres wide in position but spans all yaws; with the kernel's default
  weight (100) the median bandwidth is set by the yaw spread alone, the position kernel is
  centimetres wide and the position repulsion too weak to keep a spread.
* The penalty schedule: x4 every 15 steps up to 1e8, the ``"stochastic"`` preset of
  ``stein/methods.py`` (:func:`make_options`).
* Initial positions uniform over the table's extent (the square around its disc, up to
  25 cm above the top), a start that knows only the table; reaching the object from there needs the
  **capture stage**: for the first ``capture_steps`` steps (a fifth of the budget) the cost
  is the untruncated distance, both ways, between the model and the scene points above the
  table (``PoseProblem.set_cost_stage``, :func:`~drake_svgd.problems.pose_estimation.
  capture_cost_batch`), then the paper's cost. Without it most particles sit on empty
  table, where the paper's cost does not pull sideways (``constrained_qp_no_capture``).
* The run's finish part (``PoseProblem.projection()``, a
  :class:`~drake_svgd.problems.pose_estimation.TableProjection` in ``SvgdOptions.finish``:
  the nearest rotation about the vertical, the disc, the table top, all in closed form)
  moves every constrained particle exactly onto the constraint set inside ``Solve``, so
  the result's status, violations and costs are those of the particles returned; the
  table reports the tilt before it (what SVGD itself reached, from the part's report) and
  after.

Wall time per gradient step is split into the nearest-neighbour queries (a timing subclass
of cKDTree handed to ``make_pose_problem(nearest_neighbours=...)``), the kernel (a timing
wrapper) and the rest.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

from ..diagnostics import circular_uniformity, count_modes, kde_mode, kde_peaks, univariate_kde
from ..geometry import so3_exp
from ..options import SvgdOptions
from ..stein.formulations import make_formulation
from ..stein.methods import RECIPES
from ..stein.se3_kernel import SE3Kernel
from ..stein.step_size import Adam
from .figures import print_outputs, save_figure

__all__ = ["PoseCase", "DEFAULT_CASES", "PAPER_CLAIMS",
           "annealed_block_adam",
           "table_position_box", "near_position_box", "make_options",
           "projection_report", "EXTRA_CASES", "TimedKernel",
           "TimedKDTree", "PoseRow", "PoseReport", "run_pose_estimation", "format_table",
           "plot_pose_estimation", "add_arguments", "run_cli"]


@dataclass(frozen=True)
class PoseCase:
    """One run: with or without the table constraints, a formulation, an initial draw."""

    name: str
    constrained: bool
    formulation: str
    initial: str          # "broad" or "stein_icp" (PoseProblem.initial_particles kinds)
    description: str
    capture: bool = True  # capture cost first (see run_pose_estimation)
    positions: str = "table"   # "table" (the table's extent) or "near" (+-10 cm of the truth)


DEFAULT_CASES: Tuple[PoseCase, ...] = (
    PoseCase("constrained_qp", True, "quadratic_penalty", "broad",
             "Q + quadratic penalty, broad start (the paper's Fig. 5)"),
    PoseCase("constrained_al", True, "augmented_lagrangian", "broad",
             "Q + augmented Lagrangian, broad start"),
    PoseCase("unconstrained_icp", False, "quadratic_penalty", "stein_icp",
             "no constraints, Stein ICP's start (the paper's Fig. 6)"),
    PoseCase("unconstrained_broad", False, "quadratic_penalty", "broad",
             "no constraints, broad start"),
)
#: Ablations (not run by default): the paper's cost alone from the table-wide start, and
#: from positions within +-10 cm of the truth (a start that already knows the object).
EXTRA_CASES: Tuple[PoseCase, ...] = (
    PoseCase("constrained_qp_no_capture", True, "quadratic_penalty", "broad",
             "Q + quadratic penalty, broad start, the paper's cost from step 1", capture=False),
    PoseCase("constrained_qp_near", True, "quadratic_penalty", "broad",
             "Q + quadratic penalty, positions +-10 cm of the truth, paper's cost only",
             capture=False, positions="near"),
    PoseCase("unconstrained_icp_near", False, "quadratic_penalty", "stein_icp",
             "no constraints, Stein ICP's start, positions +-10 cm, paper's cost only",
             capture=False, positions="near"),
)
CASES_BY_NAME = {c.name: c for c in DEFAULT_CASES + EXTRA_CASES}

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
        self.paused = False

    def query(self, x, *args, **kwargs):
        start = time.perf_counter()
        out = super().query(x, *args, **kwargs)
        if not self.paused:
            self.seconds += time.perf_counter() - start
            self.calls += 1
            self.points += int(np.asarray(x).size // 3)
        return out

    def pause(self) -> None:
        """Stop counting (later queries still work)."""
        self.paused = True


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
    off_table_fraction: float       # share with x^2 + y^2 > r^2 (by more than 1e-6 m^2)
    on_table_top_fraction: float    # share with z exactly the table top (on the bound)
    svgd_max_tilt_angle: float      # before the finish projection (= max_tilt_angle if none)
    svgd_tilt_exact_fraction: float
    svgd_feasible_fraction: float
    restoration_moved: int          # particles the projection moved (0 without constraints)
    restoration_max_rotation: float
    restoration_max_position: float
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
    capture_steps: int = 0
    positions: str = "table"        # initial positions: the table's extent or near the truth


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
    capture_steps: int = 0
    model_radius: float = 0.0
    model_height: float = 0.0
    model_base: bool = False
    particles: Dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    initial_particles: Dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    scene_cloud: Optional[np.ndarray] = field(repr=False, default=None)
    figures: Dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict:
        out = {k: v for k, v in asdict(self).items()
               if k not in ("particles", "initial_particles", "scene_cloud",
                            "rows")}
        out["rows"] = [asdict(r) for r in self.rows]
        out["particles"] = {k: v.tolist() for k, v in self.particles.items()}
        out["paper_claims"] = PAPER_CLAIMS
        return out


def projection_report(result) -> Optional[dict]:
    """The report of the run's :class:`TableProjection` finish part, or None if it had none."""
    reports = (result.restoration or {}).get("finish", [])
    return next((r for r in reports if r.get("name") == "table_projection"), None)


def _row(case: PoseCase, problem, result, wall: float, kernel: TimedKernel,
         trees: Sequence["TimedKDTree"], capture_steps: int) -> PoseRow:
    """Score one case from its result alone: the particles it returns and its violations;
    what SVGD left before the finish projection comes from the projection's report."""
    P = result.particles
    n = P.shape[0]
    p_true = problem.X_WO_true[:3, 3]
    errors = problem.pose_errors(P)
    tilt = problem.tilt(P)
    projection = projection_report(result)
    mode = kde_mode(P[:, :3])
    mean = P[:, :3].mean(axis=0)
    yaw_r, yaw_sector = circular_uniformity(problem.yaw(P))
    steps = max(result.num_gradient_steps, 1)
    nn = sum(t.seconds for t in trees)
    points = sum(t.points for t in trees)
    rest = wall - nn - kernel.seconds
    r2 = problem.table_radius ** 2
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
        off_table_fraction=float(np.mean(P[:, 0] ** 2 + P[:, 1] ** 2 > r2 + 1e-6)),
        on_table_top_fraction=float(np.mean(P[:, 2] == problem.table_height)),
        svgd_max_tilt_angle=(float(tilt.max()) if projection is None
                             else projection["max_tilt_before"]),
        svgd_tilt_exact_fraction=(float(np.mean(tilt <= TILT_TOLERANCE)) if projection is None
                                  else projection["num_upright_before"] / n),
        svgd_feasible_fraction=(float(result.feasible.mean()) if projection is None
                                else projection["num_feasible_before"] / n),
        restoration_moved=0 if projection is None else projection["num_restored"],
        restoration_max_rotation=(0.0 if projection is None
                                  else projection["max_rotation_change"]),
        restoration_max_position=(0.0 if projection is None
                                  else projection["max_position_change"]),
        mode_position_error=(mode - p_true).tolist(),
        mode_position_error_norm=float(np.linalg.norm(mode - p_true)),
        mean_position_error=(mean - p_true).tolist(),
        mean_position_error_norm=float(np.linalg.norm(mean - p_true)),
        median_position_error=float(np.median(errors.position_norm)),
        within_2cm_fraction=float(np.mean(errors.position_norm < 0.02)),
        modes_x=count_modes(P[:, 0]), modes_y=count_modes(P[:, 1]), modes_z=count_modes(P[:, 2]),
        z_mode_values=[z - float(p_true[2]) for z in kde_peaks(P[:, 2])],
        yaw_resultant=yaw_r, yaw_max_sector_ratio=yaw_sector, wall_time=wall,
        seconds_per_step=wall / steps, nn_seconds_per_step=nn / steps,
        kernel_seconds_per_step=kernel.seconds / steps, rest_seconds_per_step=rest / steps,
        nn_points_per_step=points / steps,
        capture_steps=int(capture_steps) if case.capture else 0, positions=case.positions)


#: Adam's preconditioner (positions in m, rotations in rad): the Stein direction's position
#: part is ~10x its rotation part at alpha = 1e3, and a tilt of up to pi must be removed
#: within the run while positions move by centimetres.
ADAM_SCALE = (0.5, 0.5, 0.5, 3.0, 3.0, 3.0)


def annealed_block_adam(max_steps: int, step_size: float = 1e-2,
                        final_step_size: float = 1e-7) -> Adam:
    """The experiment's step rule: rate held for 40 % of the budget, annealed to 90 %.

    Not per coordinate: per-coordinate Adam moves every coordinate by about the rate
    whatever its share of the direction, so small systematic yaw components of the
    penalty's pull are blown up to full steps and the yaw, which should be uniform,
    concentrates. One norm per particle *and block* (``blocks=(3, 3)``: position, rotation):
    with a single norm per particle the upright penalty's pull on the rotation, which grows
    with the penalty (x4 every 15 steps), takes the whole step and the positions freeze;
    within a block the ratios between coordinates survive.
    """
    anneal_start = int(0.4 * max_steps)
    return Adam(normalisation="block", blocks=(3, 3), step_size=step_size,
                final_step_size=final_step_size, anneal_start=anneal_start,
                anneal_steps=max(1, int(0.9 * max_steps) - anneal_start),
                scale=ADAM_SCALE, eps=1e-12)


def table_position_box(table_radius: float, table_height: float,
                       height: float = 0.25) -> Tuple[np.ndarray, np.ndarray]:
    """The broad start: the square around the table's disc, from its top up to ``height``."""
    return (np.array([-table_radius, -table_radius, table_height]),
            np.array([table_radius, table_radius, table_height + height]))


def near_position_box(p_WO: Sequence[float], table_height: float,
                      half_width: float = 0.1) -> Tuple[np.ndarray, np.ndarray]:
    """The narrow start (ablation): +-``half_width`` around the true x, y; z from the top up.

    About the paper cost's capture range: it sees a scene point only within ``d_max`` of a
    model point, so a can more than ~d_max + its radius from the real one feels only the
    flat table top, which pulls down but not sideways.
    """
    p = np.asarray(p_WO, float)
    return (np.array([p[0] - half_width, p[1] - half_width, table_height]),
            np.array([p[0] + half_width, p[1] + half_width, table_height + half_width]))


#: Penalty caps (x4 per outer iteration from 1). The quadratic penalty needs c ~ 1e8 for an
#: offset s / 2c below 1e-6. The augmented Lagrangian gets the same cap: with a lower cap
#: its multipliers integrate the stochastic jitter of h (2 c h per update) and the tilts
#: left at the end grow as the cap falls (docs/measurements.md: the cap study).
MAX_PENALTY = {"quadratic_penalty": 1e8, "augmented_lagrangian": 1e8}


def make_options(problem, subset_rng: np.random.Generator, *, formulation: str, max_steps: int,
                 alpha: float = 1000.0, translation_weight: float = 1e4,
                 inner_max_steps: int = 15, step_rule=None, kernel=None, seed: int = 0,
                 max_penalty: Optional[float] = None, capture_steps: int = 0,
                 project: bool = True, verbose: bool = False) -> SvgdOptions:
    """SvgdOptions of the experiment: the ``"stochastic"`` preset (Q method, penalty from 1
    x4 every ``inner_max_steps`` steps) with ``formulation``, the SE(3) kernel, the annealed
    block Adam of :func:`annealed_block_adam` and a fresh subset every step; with ``project`` and
    a constrained ``problem`` the run ends with ``problem.projection()`` (the preset's own
    finish is empty), so the result describes the projected particles. The tolerance is
    the experiment's 1e-6 (``TILT_TOLERANCE``): feasible, and upright, mean within it.

    ``inner_max_steps = 15``: the stochastic inner loop rarely meets the displacement test,
    so the penalty grows by 4 every 15 steps and reaches its cap 1e8 (so the quadratic
    penalty's offset ``s / 2c`` is below 1e-6) after 200 steps. Not scaled with the budget:
    a particle needs ~100 steps at the full rate to remove a tilt of up to pi, and a faster
    penalty growth takes Adam's per-particle normalisation from the position part, leaving
    larger tilts and position errors.
    """
    preset = RECIPES["stochastic"]
    cap = MAX_PENALTY[formulation] if max_penalty is None else max_penalty
    schedule = {**preset.formulation.schedule(), "max_penalty": cap}
    recipe = preset.replace(
        formulation=make_formulation(formulation, **schedule),
        budget=preset.budget._replace(inner_max_steps=int(inner_max_steps)))
    finish = (problem.projection(),) if project and problem.constrained else None
    return SvgdOptions(
        alpha=alpha, seed=seed, method=recipe, finish=finish, tolerance=TILT_TOLERANCE,
        kernel=kernel if kernel is not None else SE3Kernel(translation_weight=translation_weight),
        step_rule=step_rule if step_rule is not None else annealed_block_adam(max_steps),
        max_steps=int(max_steps),
        before_step=_before_step(problem, subset_rng, capture_steps), verbose=verbose)


def _before_step(problem, subset_rng: np.random.Generator, capture_steps: int):
    """Before gradient step ``k`` (0-based): the capture cost while ``k < capture_steps``,
    then the paper's; a fresh model subset every step."""
    def hook(step: int) -> None:
        problem.set_cost_stage("capture" if step < capture_steps else "paper")
        problem.resample_subset(subset_rng)
    return hook


def run_pose_estimation(num_particles: int = 300, max_steps: int = 500, alpha: float = 1000.0,
                        subset_size: int = 100, seed: int = 0, d_max: float = 0.05,
                        translation_weight: float = 1e4, step_size: float = 1e-2,
                        final_step_size: float = 1e-7, inner_max_steps: int = 15,
                        capture_steps: Optional[int] = None, restore: bool = True,
                        cases: Sequence[PoseCase] = DEFAULT_CASES,
                        model_points: int = 2000, model_radius_ratio: float = 1.03,
                        model_height_ratio: float = 0.95, model_base: bool = False,
                        out_dir: Optional[str] = "results/pose_estimation",
                        make_figure: bool = True, verbose: bool = False,
                        log=print) -> PoseReport:
    """Render the scene once, then run every case from the same seeds and score it.

    The rate of the core's annealed Adam falls from ``step_size`` to ``final_step_size``
    between 40 % and 90 % of ``max_steps`` (:func:`annealed_block_adam`). Cases with
    ``capture=True`` use the capture cost for the first ``capture_steps`` steps (default
    ``max_steps // 5``), then the paper's. With ``restore`` every constrained run ends with
    the closed-form projection as its finish part (:func:`make_options`). The model is a
    cylinder ``model_radius_ratio`` x ``model_height_ratio`` the rendered can's size (with its
    base disc if ``model_base``). Every case draws its initial particles and its model
    subsets from generators seeded by ``seed``, so all cases see the same subsets.
    """
    from ..problems.pose_estimation import (
        CAN_HEIGHT,
        CAN_RADIUS,
        TABLE_HEIGHT,
        TABLE_RADIUS,
        make_pose_problem,
        render_scene_cloud,
        sample_model_cloud,
    )
    from ..solver import SvgdSolver

    if not isinstance(num_particles, (int, np.integer)) or num_particles < 2:
        raise ValueError(f"`num_particles` must be an int >= 2; received {num_particles!r}")
    if not isinstance(max_steps, (int, np.integer)) or max_steps < 2:
        raise ValueError(f"`max_steps` must be an int >= 2; received {max_steps!r}")
    if capture_steps is None:
        capture_steps = max_steps // 5
    if not (isinstance(capture_steps, (int, np.integer)) and 0 <= capture_steps < max_steps):
        raise ValueError(f"`capture_steps` must be an int in [0, max_steps); received "
                         f"{capture_steps!r}")
    if not cases:
        raise ValueError("`cases` must name at least one case")
    start_all = time.perf_counter()
    scene, metadata = render_scene_cloud(seed)
    radius, height = model_radius_ratio * CAN_RADIUS, model_height_ratio * CAN_HEIGHT
    model = sample_model_cloud(model_points, np.random.default_rng(seed + 1), radius=radius,
                               height=height, base=model_base)
    boxes = {"table": table_position_box(TABLE_RADIUS, TABLE_HEIGHT),
             "near": near_position_box(metadata.p_WO, TABLE_HEIGHT)}
    rows: List[PoseRow] = []
    report = PoseReport(num_particles=int(num_particles), alpha=float(alpha),
                        subset_size=int(subset_size), max_steps=int(max_steps),
                        d_max=float(d_max), translation_weight=float(translation_weight),
                        seed=int(seed), scene_points=int(scene.shape[0]),
                        render_seconds=time.perf_counter() - start_all,
                        p_WO_true=metadata.p_WO.tolist(), rows=rows,
                        capture_steps=int(capture_steps), model_radius=float(radius),
                        model_height=float(height), model_base=bool(model_base),
                        scene_cloud=scene)
    for case in cases:
        subset_rng = np.random.default_rng(seed + 2)
        trees: List[TimedKDTree] = []

        def timed_tree(points, trees=trees):
            trees.append(TimedKDTree(points))
            return trees[-1]

        problem = make_pose_problem(scene, model, subset_size=subset_size, d_max=d_max,
                                    rng=subset_rng, constrained=case.constrained,
                                    outlier_cost="d_max", X_WO_true=metadata.X_WO,
                                    position_box=boxes[case.positions],
                                    nearest_neighbours=timed_tree)
        X0 = problem.initial_particles(int(num_particles), np.random.default_rng(seed + 3),
                                       kind=case.initial)
        kernel = TimedKernel(SE3Kernel(translation_weight=translation_weight))
        options = make_options(problem, subset_rng, formulation=case.formulation,
                               max_steps=max_steps, alpha=alpha, inner_max_steps=inner_max_steps,
                               step_rule=annealed_block_adam(max_steps, step_size, final_step_size),
                               kernel=kernel, seed=seed,
                               capture_steps=capture_steps if case.capture else 0,
                               project=restore, verbose=verbose)
        start = time.perf_counter()
        result = SvgdSolver().Solve(problem.prog, X0, options)
        wall = time.perf_counter() - start
        for tree in trees:        # later queries (none here) are not part of the SVGD steps
            tree.pause()
        problem.set_cost_stage("paper")
        row = _row(case, problem, result, wall, kernel, trees, capture_steps)
        rows.append(row)
        report.particles[case.name] = result.particles
        report.initial_particles[case.name] = X0
        if log is not None:
            log(f"  {case.name:26s} mode err {1e3 * row.mode_position_error_norm:6.1f} mm, "
                f"mean err {1e3 * row.mean_position_error_norm:6.1f} mm, max tilt "
                f"{row.max_tilt_angle:.1e} (SVGD {row.svgd_max_tilt_angle:.1e}), "
                f"< 2 cm {row.within_2cm_fraction:.2f}, {row.gradient_steps} steps, "
                f"{wall:.0f} s")
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if make_figure:
            for case in cases:
                report.figures[case.name] = str(plot_pose_estimation(
                    report, case.name, out / f"pose_estimation_{case.name}.png"))
            report.figures["scene"] = str(plot_scene(report, out / "scene_cloud.png"))
            if len(cases) > 1:
                report.figures["comparison"] = str(plot_comparison(
                    report, out / "pose_estimation_comparison.png"))
        (out / "pose_estimation.json").write_text(json.dumps(report.to_json(), indent=2))
        (out / "pose_estimation.md").write_text(format_table(report))
    return report


# --------------------------------------------------------------------------- table
def format_table(report: PoseReport) -> str:
    """Markdown: per case the pose errors, the constraint numbers, the marginals, the time."""
    base = " with its base disc" if report.model_base else ""
    lines = [
        f"Constrained Stein ICP (paper Sec. V-C): {report.num_particles} particles, "
        f"alpha = {report.alpha:g}, {report.subset_size} model points per step (a fresh "
        f"subset every step), d_max = {report.d_max:g} m (outliers cost d_max), SE(3) kernel "
        f"translation weight {report.translation_weight:g}, {report.max_steps} steps "
        f"(capture cost for the first {report.capture_steps} where 'capture' says so), "
        "Q method, annealed Adam; constrained cases end with the exact projection onto the "
        "constraints. "
        f"Scene: {report.scene_points} points rendered by Drake; true p_WO = "
        f"({', '.join(f'{v:.3f}' for v in report.p_WO_true)}); model cylinder r = "
        f"{1e3 * report.model_radius:.1f} mm, h = {1e3 * report.model_height:.1f} mm{base} "
        "(rendered can: 33.0, 122.0 mm).",
        "",
        "| case | start | capture | mode err [mm] (x, y, z) | mean err [mm] (x, y, z) "
        "| median err [mm] | < 2 cm | max tilt SVGD / final [rad] | tilt <= 1e-6 SVGD / final "
        "| below table | off table | feasible | modes x/y/z | z peaks - z_true [mm] "
        "| z on the table top | yaw R "
        "| s/step (NN, kernel, rest) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report.rows:
        mode = ", ".join(f"{1e3 * v:.1f}" for v in r.mode_position_error)
        mean = ", ".join(f"{1e3 * v:.1f}" for v in r.mean_position_error)
        peaks = ", ".join(f"{1e3 * v:.1f}" for v in r.z_mode_values)
        name = r.case if not r.constrained else f"{r.case} ({r.formulation})"
        start = f"{r.initial}, {r.positions}"
        lines.append(
            f"| {name} | {start} | {r.capture_steps} | {1e3 * r.mode_position_error_norm:.1f} "
            f"({mode}) | {1e3 * r.mean_position_error_norm:.1f} ({mean}) | "
            f"{1e3 * r.median_position_error:.1f} | {r.within_2cm_fraction:.2f} | "
            f"{r.svgd_max_tilt_angle:.1e} / {r.max_tilt_angle:.1e} | "
            f"{r.svgd_tilt_exact_fraction:.2f} / {r.tilt_exact_fraction:.2f} | "
            f"{r.below_table_fraction:.2f} | {r.off_table_fraction:.2f} | "
            f"{r.feasible_fraction:.2f} | "
            f"{r.modes_x}/{r.modes_y}/{r.modes_z} | {peaks} | {r.on_table_top_fraction:.2f} | "
            f"{r.yaw_resultant:.2f} | "
            f"{r.seconds_per_step:.3f} ({r.nn_seconds_per_step:.3f}, "
            f"{r.kernel_seconds_per_step:.3f}, {r.rest_seconds_per_step:.3f}) |")
    n = report.num_particles
    lines += [
        "",
        "Errors against the true pose. 'SVGD' = the particles as SVGD left them, 'final' = "
        "the result's particles, after the run's finish projection (constrained cases; it "
        "moved at most "
        + ", ".join(f"{r.case}: {r.restoration_moved} particles by <= "
                    f"{r.restoration_max_rotation:.1e} rad, "
                    f"{1e3 * r.restoration_max_position:.1e} mm"
                    for r in report.rows if r.constrained)
        + "). feasible = the result's violations (the solver's own verdict) within 1e-6 (1 "
        f"for the unconstrained). yaw R = |mean exp(i yaw)|: 0 for a uniform yaw; n = {n} uniform "
        f"samples give about {np.sqrt(np.pi / (4 * n)):.2f}. Modes: local maxima of the "
        "univariate KDE above 10 % of its peak; 'z on the table top': particles exactly on "
        "the bound z = table top (the Q method projects onto it). NN = nearest-neighbour "
        "queries of the ICP "
        f"cost ({report.rows[0].nn_points_per_step:.0f} points per step), kernel = SE(3) "
        "kernel, rest = everything else in the solver's loop.",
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
    R = so3_exp(X[:, 3:])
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
    outlines = _outline_points(P, report.model_radius or 1.03 * CAN_RADIUS,
                               report.model_height or 0.95 * CAN_HEIGHT)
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
        kde = univariate_kde(values)
        if kde is None:
            ax.axvline(values[0], color="tab:red")
            ax.set_xlim(values[0] - 1e-6, values[0] + 1e-6)    # the tolerance, for scale
            ax.set_title(f"all {values.size} particles = {values[0]:.1e}", fontsize=7)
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


def plot_comparison(report: PoseReport, path) -> Path:
    """What the constraints buy: every case's final positions on the table (top view), and
    the distributions of position error, tilt and height over the particles."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..problems.pose_estimation import TABLE_HEIGHT, TABLE_RADIUS, tilt_angle

    names = [r.case for r in report.rows]
    p_true = np.asarray(report.p_WO_true)
    S = report.scene_cloud
    Ss = S[::max(1, S.shape[0] // 8000)]
    cols = max(3, min(4, len(names)))
    top_rows = -(-len(names) // cols)
    fig = plt.figure(figsize=(3.3 * cols, 3.2 * (top_rows + 1)))
    grid = fig.add_gridspec(top_rows + 1, cols)
    circle = np.linspace(0, 2 * np.pi, 200)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, name in enumerate(names):
        ax = fig.add_subplot(grid[j // cols, j % cols])
        P, X0 = report.particles[name], report.initial_particles[name]
        ax.scatter(Ss[:, 0], Ss[:, 1], s=0.2, color="0.8")
        ax.plot(TABLE_RADIUS * np.cos(circle), TABLE_RADIUS * np.sin(circle), "b-", lw=0.6)
        ax.scatter(X0[:, 0], X0[:, 1], s=2, color="0.5", label="start")
        ax.scatter(P[:, 0], P[:, 1], s=3, color=colors[j % len(colors)], label="final")
        ax.plot(*p_true[:2], "k+", ms=10)
        ax.set_aspect("equal")
        ax.set_title(name, fontsize=8)
        ax.tick_params(labelsize=6)
    axes = np.array([[fig.add_subplot(grid[top_rows, k]) for k in range(3)]])
    ax_err, ax_tilt, ax_z = axes[0, 0], axes[0, 1], axes[0, 2]
    for j, name in enumerate(names):
        P = report.particles[name]
        c = colors[j % len(colors)]
        err = np.sort(np.linalg.norm(P[:, :3] - p_true, axis=1))
        q = np.arange(1, err.size + 1) / err.size
        ax_err.plot(1e3 * err, q, color=c, label=name)
        tilt = np.sort(np.maximum(tilt_angle(P), 1e-16))
        ax_tilt.plot(tilt, q, color=c, label=name)
        ax_z.plot(1e3 * np.sort(P[:, 2] - TABLE_HEIGHT), q, color=c, label=name)
    ax_err.set_xscale("log")
    ax_err.set_xlabel("|p - p_true| [mm]", fontsize=7)
    ax_tilt.set_xscale("log")
    ax_tilt.axvline(TILT_TOLERANCE, color="k", lw=0.5, ls="--")
    ax_tilt.set_xlabel("tilt of the can's axis [rad] (dashed: 1e-6; exact 0 drawn at 1e-16)",
                       fontsize=7)
    ax_z.axvline(0.0, color="k", lw=0.5, ls="--")
    ax_z.set_xlabel("z - table top [mm] (dashed: the table)", fontsize=7)
    for ax in (ax_err, ax_tilt, ax_z):
        ax.set_ylabel("fraction of particles", fontsize=7)
        ax.tick_params(labelsize=6)
    ax_err.legend(fontsize=6)
    fig.suptitle("With and without the table constraints: final particles (top), "
                 "cumulative distributions (bottom)", fontsize=9)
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
                        choices=list(CASES_BY_NAME),
                        help="default: the four main cases; ablations: "
                        + ", ".join(c.name for c in EXTRA_CASES))
    parser.add_argument("--capture-steps", type=int, default=None,
                        help="steps on the capture cost (default max_steps // 5)")
    parser.add_argument("--no-restore", action="store_true",
                        help="end the constrained runs without the exact projection onto "
                        "the constraints")
    parser.add_argument("--model-height-ratio", type=float, default=0.95)
    parser.add_argument("--model-radius-ratio", type=float, default=1.03)
    parser.add_argument("--model-base", action="store_true",
                        help="sample the model's base disc too")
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
                                 capture_steps=args.capture_steps,
                                 restore=not args.no_restore,
                                 model_height_ratio=args.model_height_ratio,
                                 model_radius_ratio=args.model_radius_ratio,
                                 model_base=args.model_base, out_dir=args.out,
                                 verbose=args.verbose)
    print()
    print(format_table(report))
    print_outputs(report.figures, args.out, "pose_estimation", start)
    return 0
