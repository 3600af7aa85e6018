"""The paper's arm IK experiment (Sec. V-B): an SE(3) Gaussian of end-effector poses on the
placement manifold, sampled in joint space by the Q, p and hybrid methods.

Used by ``drake-svgd ik``, by ``examples/arm_ik`` and by the tests (at a small size).

What is measured, per cell (method x formulation x number of particles):

* ``steps_to_feasible``: gradient steps until *every* particle is feasible to 1e-6 (read
  from the history at the end of each outer iteration; the paper's number), and the wall
  time to that point; with a Gauss-Newton restoration after the run, the run's steps and
  time when every particle is feasible after it (the number restored is in the row).
* every final particle against ``prog.CheckSatisfied`` at 1e-6, the joint limits and the
  table clearance (``ArmIkProblem.check_particles``).
* the distribution: mean alpha f and its Kolmogorov-Smirnov distance to an independent
  reference sampler of the same target (``diagnostics.manifold_random_walk`` on the constraint
  manifold, started from the SNOPT solutions), and the spread table (pairwise SE(3) pose
  distances, distance to the target).

Two designs are compared (the ablation table adds one change at a time):

* ``"paper"``: the paper's plain form: one shared backtracking step, inner loops of up to
  200 steps, penalties from 1, initial particles uniform in the whole joint box.
* ``"ours"``: one backtracking step per particle (a stiff particle does not set everyone's
  step), short inner loops (20 steps) with penalties from 10 growing 4x to 1e8 (the
  schedule, not the inner convergence test, drives feasibility), and initial particles
  uniform in the central half of every joint range (the repulsion then does not start
  particles pinned on joint limits, where the Q method's clipped steps cannot reach h = 0).
  The Q method uses a row-normalised RBF kernel (x0.3 bandwidth: without it the particles
  freeze far above the reference's mean alpha f), stops two outer iterations after
  the penalty cap and restores the rare particle left in a local conflict of the
  constraints by Gauss-Newton; the p method uses the row-normalised kernel with a local
  bandwidth (its own constraint pull is otherwise divided by n), the hybrid a local
  bandwidth.

alpha = 10 is our choice (the paper does not state it): the Gaussian's standard deviation
along each free twist direction is then 1/sqrt(2 alpha) ~ 0.22 rad / 0.22 m.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .. import multistart
from ..diagnostics import (
    count_distinct,
    farthest_points,
    manifold_random_walk,
    pairwise_se3_distances,
    project_along_normals,
    steps_to_tolerance,
)
from ..options import SvgdOptions
from ..problems.arm_ik import ArmIkProblem, make_arm_ik_problem
from ..stein.drivers import Budget
from ..stein.kernels import RBFKernel
from ..stein.methods import RECIPES, Recipe, get_recipe
from .figures import save_figure

__all__ = ["PAPER_STEPS", "DESIGNS", "ABLATION", "IkRow", "SnoptReport",
           "ArmIkReport", "SpreadRow", "initial_particles", "run_cell", "run_snopt", "run_arm_ik",
           "reference_samples",
           "pairwise_pose_distances", "spread_row", "format_table", "format_ablation",
           "format_snopt", "format_spread", "plot_arm_ik",
           "add_arguments", "run_cli"]

DEFAULT_ALPHA = 10.0
TOLERANCE = 1e-6

#: The paper's gradient-step counts (Sec. V-B text): (method, formulation, n) -> steps.
#: None: did not converge within the stated budget (100,000 steps).
PAPER_STEPS: Dict[Tuple[str, str, int], Optional[int]] = {
    ("Q", "augmented_lagrangian", 50): 4000, ("Q", "quadratic_penalty", 50): 4000,
    ("p", "augmented_lagrangian", 50): None, ("p", "augmented_lagrangian", 10): 100_000,
}

#: The schedule of our designs: penalties from 10, x4 per outer iteration, capped at 1e8,
#: inner loops of at most 20 steps (the schedule, not the inner test, drives feasibility).
_SCHEDULE = {"budget": Budget(inner_max_steps=20),
             "formulation": RECIPES["manifold"].formulation}
_PER_PARTICLE = {"step_rule": "per_particle_line_search"}

#: name -> {method: (initial box fraction, recipe)}. The box fraction is the part of every
#: joint range the initial particles are drawn from, uniformly, around its centre. "ours"
#: are presets of ``stein/methods.py``:
#:
#: * ``"manifold"`` (Q): a row-normalised RBF kernel x0.3. With the plain kernel a
#:   particle's own cost pull is divided by n while its constraint pull is not, so the
#:   particles become feasible long before their cost pulls them together (their mean
#:   alpha f stays far above the reference's; the narrower bandwidth brings it close).
#:   Once the penalty is at its cap the particles stop moving (steps ~1/penalty), so the
#:   run stops two outer iterations later and the few caught in a local conflict of the
#:   constraints (an arm folded under the table edge with a joint on its limit) are
#:   restored by Gauss-Newton.
#: * ``"manifold_p"``: the row-normalised kernel with a local bandwidth (x0.05), so each
#:   particle's own constraint pull is not divided by n and its neighbours' differently
#:   oriented constraint gradients barely mix in.
#: * ``"manifold_hybrid"``: the hybrid's p phase with a local bandwidth under its penalty
#:   cap 100, then Gauss-Newton restoration of every particle left outside.
DESIGNS: Dict[str, Dict[str, Tuple[float, Recipe]]] = {
    "paper": {"Q": (1.0, RECIPES["Q"]), "p": (1.0, RECIPES["p"]),
              "hybrid": (1.0, RECIPES["hybrid"])},
    "ours": {"Q": (0.5, RECIPES["manifold"]), "p": (0.5, RECIPES["manifold_p"]),
             "hybrid": (0.5, RECIPES["manifold_hybrid"])},
}

_Q_SCHEDULED = RECIPES["Q"].replace(**_PER_PARTICLE, **_SCHEDULE)
_P_SCHEDULED = RECIPES["p"].replace(**_PER_PARTICLE, **_SCHEDULE)

#: The ablation at one particle count: each row adds one change to the row above
#: (label, method, formulation, box fraction, recipe).
ABLATION: Tuple[Tuple[str, str, str, float, Recipe], ...] = (
    ("paper: Q-AL, shared step, whole box", "Q", "augmented_lagrangian", 1.0, RECIPES["Q"]),
    ("+ per-particle steps", "Q", "augmented_lagrangian", 1.0,
     RECIPES["Q"].replace(**_PER_PARTICLE)),
    ("+ short inner loops, penalty 10 -> 1e8", "Q", "augmented_lagrangian", 1.0, _Q_SCHEDULED),
    ("+ start in the central half of the box", "Q", "augmented_lagrangian", 0.5, _Q_SCHEDULED),
    ("+ row-normalised kernel, bandwidth x0.3", "Q", "augmented_lagrangian", 0.5,
     _Q_SCHEDULED.replace(kernel=RECIPES["manifold"].kernel)),
    ("+ stop 2 outer iterations after the cap, Gauss-Newton for the rest (= ours, Q)", "Q",
     "augmented_lagrangian", *DESIGNS["ours"]["Q"]),
    ("ours, no repulsion (independent kernel)", "Q", "augmented_lagrangian", 0.5,
     RECIPES["manifold"].replace(kernel="independent")),
    ("Q settings of row 3 as p method (RBF, box by tanh)", "p", "augmented_lagrangian", 0.5,
     _P_SCHEDULED),
    ("p + row-normalised kernel", "p", "augmented_lagrangian", 0.5,
     _P_SCHEDULED.replace(kernel=RBFKernel(normalization="row"))),
    ("p + row-normalised, local bandwidth x0.05 (= ours, p)", "p", "augmented_lagrangian",
     *DESIGNS["ours"]["p"]),
    ("hybrid: p (RBF, cap 100) + Gauss-Newton restoration", "hybrid",
     "augmented_lagrangian", 0.5, RECIPES["manifold_hybrid"].replace(kernel=RBFKernel())),
    ("hybrid, local bandwidth x0.05 (= ours, hybrid)", "hybrid", "augmented_lagrangian",
     *DESIGNS["ours"]["hybrid"]),
)


@dataclass
class IkRow:
    label: str
    method: str
    formulation: str
    num_particles: int
    steps_to_feasible: Optional[int]
    time_to_feasible: Optional[float]
    gradient_steps: int
    outer_iterations: int
    wall_time: float
    feasible_fraction: float
    max_violation: float
    check_satisfied_fraction: float
    within_limits_fraction: float
    min_clearance: float
    median_rotation_error: float
    median_position_error: float
    status: str
    paper_steps: Optional[int] = None
    paper_known: bool = False
    restored: int = 0
    alpha_f_mean: float = float("nan")
    ks_vs_reference: Optional[float] = None


@dataclass
class SnoptReport:
    num_solves: int
    num_success: int
    num_checked: int
    num_distinct: int
    num_at_target: int
    wall_time: float
    distinct_tolerance: float
    solutions: np.ndarray = field(repr=False, default=None)

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("solutions")
        return d


@dataclass
class ArmIkReport:
    alpha: float
    max_steps: int
    rows: List[IkRow]
    ablation: List[IkRow]
    snopt: Optional[SnoptReport]
    particles: Dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    figure: Optional[str] = None
    meshcat_html: Optional[str] = None
    spread: List["SpreadRow"] = field(default_factory=list)
    reference: Optional[np.ndarray] = field(repr=False, default=None)
    reference_acceptance: Optional[float] = None

    def to_json(self) -> dict:
        return {"alpha": self.alpha, "max_steps": self.max_steps,
                "rows": [asdict(r) for r in self.rows],
                "ablation": [asdict(r) for r in self.ablation],
                "snopt": None if self.snopt is None else self.snopt.to_json(),
                "spread": [asdict(r) for r in self.spread],
                "reference_acceptance": self.reference_acceptance,
                "figure": self.figure, "meshcat_html": self.meshcat_html}


# ----------------------------------------------------------------------------------------
# Pieces
# ----------------------------------------------------------------------------------------
def initial_particles(problem: ArmIkProblem, num_particles: int, seed: int,
                      box_fraction: float = 1.0) -> np.ndarray:
    """Uniform in the central ``box_fraction`` of every joint range (1.0: the whole box)."""
    if not 0 < box_fraction <= 1:
        raise ValueError(f"`box_fraction` must be in (0, 1], got {box_fraction!r}")
    mid = 0.5 * (problem.q_lower + problem.q_upper)
    half = 0.5 * box_fraction * (problem.q_upper - problem.q_lower)
    rng = np.random.default_rng(seed)
    return rng.uniform(mid - half, mid + half, size=(int(num_particles), problem.num_q))


def run_cell(problem: ArmIkProblem, label: str, method: str, formulation: str,
             num_particles: int, box_fraction: float, recipe: Union[str, Recipe],
             alpha: float, max_steps: int, seed: int = 0, verbose: bool = False,
             reference_alpha_f: Optional[np.ndarray] = None) -> Tuple[IkRow, np.ndarray]:
    """One SVGD run from its own initial draw; returns the row and the final particles.

    ``method`` ("Q", "p", "hybrid") labels the row; ``recipe`` (a ``RECIPES`` name or a
    ``Recipe``) is what runs, with its formulation set to ``formulation`` (its schedule
    stays). A
    recipe that ends with a restoration (``finish=(Restore(),)``, feasible particles are
    not moved) reports how many it moved in ``restored`` (the hybrid's own finish is not
    counted). ``reference_alpha_f``: alpha f of reference draws, for the row's KS distance.
    """
    from scipy.stats import ks_2samp

    from ..solver import SvgdSolver
    X0 = initial_particles(problem, num_particles, seed, box_fraction)
    recipe = get_recipe(recipe)
    if recipe.formulation != formulation:
        recipe = recipe.replace(formulation=formulation)
    options = SvgdOptions(num_particles=num_particles, alpha=alpha, seed=seed, method=recipe,
                          max_steps=max_steps, tolerance=TOLERANCE, verbose=verbose)
    start = time.perf_counter()
    result = SvgdSolver().Solve(problem.prog, X0, options)
    elapsed = time.perf_counter() - start
    steps, t_feasible = steps_to_tolerance(result.history, TOLERANCE)
    Q = np.array(result.particles)
    feasible, violations = result.feasible, result.violations
    # The hybrid's own finish is not counted here: "restored" is the design's choice.
    restored = result.num_restored if method != "hybrid" else 0
    if method == "hybrid" or restored:
        # Exact feasibility comes from the restoration after the last gradient step.
        steps, t_feasible = ((result.num_gradient_steps, elapsed) if feasible.all()
                             else (None, None))
    check = problem.check_particles(Q, tol=TOLERANCE)
    af = alpha * problem.cost_batch(Q)[0]
    errors = problem.pose_errors(Q)
    key = (method, formulation, num_particles)
    row = IkRow(label=label, method=method, formulation=formulation,
                num_particles=num_particles, steps_to_feasible=steps,
                time_to_feasible=t_feasible, gradient_steps=result.num_gradient_steps,
                outer_iterations=result.num_outer_iterations, wall_time=elapsed,
                feasible_fraction=float(feasible.mean()),
                max_violation=float(violations.max()),
                check_satisfied_fraction=float(check["satisfied"].mean()),
                within_limits_fraction=float(check["within_limits"].mean()),
                min_clearance=float(check["min_clearance"].min()),
                median_rotation_error=float(np.median(errors[:, 0])),
                median_position_error=float(np.median(errors[:, 1])),
                status=(result.status.value if not restored else
                        f"{result.status.value} after {restored} restored"),
                paper_steps=PAPER_STEPS.get(key),
                paper_known=key in PAPER_STEPS, restored=restored,
                alpha_f_mean=float(af.mean()),
                ks_vs_reference=(None if reference_alpha_f is None else
                                 float(ks_2samp(af, reference_alpha_f).statistic)))
    return row, Q


def run_snopt(problem: ArmIkProblem, initial: np.ndarray,
              distinct_tolerance: float = 1e-3) -> Optional[SnoptReport]:
    """Independent SNOPT solves of the same program, one per initial particle.

    Success: SNOPT reports success *and* the solution passes ``check_particles`` at 1e-6.
    None when SNOPT is not available.
    """
    if not multistart.available("snopt"):
        return None
    # prog's only decision variables are q, so its solutions are in q order.
    solved = multistart.solve_from_starts(problem.prog, initial, "snopt")
    success = int(solved.success.sum())
    elapsed = solved.wall_time
    Q = solved.solutions[solved.success].reshape(-1, problem.num_q)
    checked = np.zeros(0, dtype=bool)
    at_target = 0
    if Q.shape[0]:
        c = problem.check_particles(Q, tol=TOLERANCE)
        checked = c["satisfied"] & c["within_limits"] & c["clear"]
        at_target = int(np.sum(problem.cost_batch(Q)[0] < 1e-10))
    good = Q[checked]
    return SnoptReport(num_solves=len(initial), num_success=success,
                       num_checked=int(checked.sum()),
                       num_distinct=count_distinct(good, distinct_tolerance),
                       num_at_target=at_target, wall_time=elapsed,
                       distinct_tolerance=distinct_tolerance, solutions=good)


# ----------------------------------------------------------------------------------------
# The experiment
# ----------------------------------------------------------------------------------------
def _log_row(log, row: IkRow) -> None:
    if log is None:
        return
    stf = "-" if row.steps_to_feasible is None else row.steps_to_feasible
    log(f"  {row.label:48s} n={row.num_particles:<4d} feasible after {stf} steps; "
        f"final feasible {row.feasible_fraction:.2f} ({row.restored} restored), "
        f"mean alpha f {row.alpha_f_mean:.2f}, {row.gradient_steps} steps, "
        f"{row.wall_time:.1f} s")


def _reference_run(problem, snopt: Optional[SnoptReport], alpha: float, steps: int,
                   seed: int, log):
    """The random-walk reference started from the SNOPT solutions (None without them)."""
    if not steps or snopt is None or not len(snopt.solutions):
        return None, None, None
    t0 = time.perf_counter()
    # Chains start at the solutions near the target's mode (alpha f <= 3, the 90 %
    # quantile of chi2_3 / 2): a chain started in a local minimum of f (a few SNOPT
    # solutions sit at alpha f ~7) stays there for the whole walk and over-weights a
    # region of relative density ~exp(-7).
    starts = snopt.solutions
    near = alpha * problem.cost_batch(starts)[0] <= 3.0
    if near.sum() >= 5:
        starts = starts[near]
    reference, acceptance = reference_samples(problem, starts, alpha, int(steps), seed=seed)
    reference_af = alpha * problem.cost_batch(reference)[0]
    if log is not None:
        log(f"  reference: {len(starts)} chains x {steps} steps, "
            f"acceptance {acceptance:.2f}, mean alpha f {reference_af.mean():.2f}, "
            f"{time.perf_counter() - t0:.0f} s")
    return reference, acceptance, reference_af


def _spread_rows(report: "ArmIkReport", problem, design: str, alpha: float,
                 reference_af) -> None:
    if report.reference is not None:
        report.spread.append(spread_row(problem, "reference (random walk)", report.reference,
                                        alpha))
    for key, Q in report.particles.items():
        method, formulation, n = key.split("/")
        if formulation == "augmented_lagrangian":
            report.spread.append(spread_row(problem, f"{method}/AL ({design})", Q, alpha,
                                            reference_af))
    snopt = report.snopt
    if snopt is not None and len(snopt.solutions):
        report.spread.append(spread_row(problem, "SNOPT solutions", snopt.solutions, alpha,
                                        reference_af))


def _write_outputs(report: "ArmIkReport", problem, out_dir: str, make_figure: bool,
                   meshcat: bool, alpha: float, log) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if make_figure:
        report.figure = str(plot_arm_ik(report, problem, out / "arm_ik.png"))
        key = _figure_key(report) if meshcat else None
        if key is not None:
            Q = report.particles[key]
            try:
                report.meshcat_html = problem.export_meshcat_html(
                    Q[farthest_points(Q)], str(out / "arm_ik_four_solutions.html"))
            except Exception as err:  # a Meshcat server may not start in a sandbox
                if log is not None:
                    log(f"  meshcat export failed: {err}")
    (out / "arm_ik.json").write_text(json.dumps(report.to_json(), indent=2))
    (out / "arm_ik.md").write_text(format_table(report) + "\n" + format_ablation(report)
                                   + "\n" + format_snopt(report.snopt) + "\n"
                                   + format_spread(report.spread, alpha))
    saved = {k.replace("/", "__"): v for k, v in report.particles.items()}
    if report.reference is not None:
        saved["reference"] = report.reference
    np.savez(out / "arm_ik_particles.npz", **saved)


def run_arm_ik(particle_counts: Sequence[int] = (10, 50, 100),
               p_particle_counts: Sequence[int] = (10, 50),
               ablation_particles: Optional[int] = 50, alpha: float = DEFAULT_ALPHA,
               max_steps: int = 1000, seed: int = 0, num_snopt: Optional[int] = 50,
               design: str = "ours", out_dir: Optional[str] = "results/arm_ik",
               make_figure: bool = True, meshcat: bool = True, verbose: bool = False,
               reference_steps: int = 600, log=print) -> ArmIkReport:
    """Main table (Q: AL and QP at every count; p: AL; hybrid), ablation, SNOPT, the spread
    of every run's final particles against a reference sampler started from the SNOPT
    solutions (``reference_steps`` random-walk steps per chain; 0 skips it), figure."""
    if design not in DESIGNS:
        raise ValueError(f"`design` must be one of {tuple(DESIGNS)}, got {design!r}")
    problem = make_arm_ik_problem()
    chosen = DESIGNS[design]
    cells = ([("Q", f, n) for n in particle_counts
              for f in ("augmented_lagrangian", "quadratic_penalty")]
             + [("p", "augmented_lagrangian", n) for n in p_particle_counts]
             + [("hybrid", "augmented_lagrangian", n) for n in particle_counts])
    rows: List[IkRow] = []
    particles: Dict[str, np.ndarray] = {}
    done: Dict[tuple, IkRow] = {}  # identical runs (same options object) are not repeated

    # SNOPT and the reference first: every SVGD row then carries its KS distance.
    snopt = None
    if num_snopt:
        snopt = run_snopt(problem, initial_particles(problem, num_snopt, seed,
                                                     chosen["Q"][0]))
        if log is not None and snopt is not None:
            log(f"  SNOPT: {snopt.num_checked}/{snopt.num_solves} solves feasible, "
                f"{snopt.num_distinct} distinct, {snopt.wall_time:.1f} s")
    reference, acceptance, reference_af = _reference_run(problem, snopt, alpha,
                                                         reference_steps, seed, log)

    for method, formulation, n in cells:
        label = f"{method}/{formulation} ({design})"
        fraction, ov = chosen[method]
        row, Q = run_cell(problem, label, method, formulation, n, fraction, ov, alpha,
                          max_steps, seed, verbose, reference_af)
        rows.append(row)
        done[(method, formulation, n, fraction, id(ov))] = row
        particles[f"{method}/{formulation}/{n}"] = Q
        _log_row(log, row)
    ablation: List[IkRow] = []
    for label, method, formulation, frac, ov in (ABLATION if ablation_particles else ()):
        same = done.get((method, formulation, ablation_particles, frac, id(ov)))
        if same is not None:
            ablation.append(dataclasses.replace(same, label=label))
            continue
        row, _ = run_cell(problem, label, method, formulation, ablation_particles, frac,
                          ov, alpha, max_steps, seed, verbose, reference_af)
        ablation.append(row)
        _log_row(log, row)
    report = ArmIkReport(alpha, max_steps, rows, ablation, snopt, particles,
                         reference=reference, reference_acceptance=acceptance)
    _spread_rows(report, problem, design, alpha, reference_af)
    if out_dir is not None:
        _write_outputs(report, problem, out_dir, make_figure, meshcat, alpha, log)
    return report


# ----------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------
def _fmt_steps(value: Optional[int]) -> str:
    return "not feasible" if value is None else str(value)


def _paper(row: IkRow) -> str:
    if not row.paper_known:
        return "-"
    return "failed in 100,000" if row.paper_steps is None else f"~{row.paper_steps:,}"


_HEADER = ("| {first} | n | steps to all feasible @1e-6 | paper steps | time to feasible [s] "
           "| steps run | run time [s] | final feasible | restored by Gauss-Newton "
           "| CheckSatisfied | in limits | min clearance [m] (capped at the influence distance) "
           "| mean alpha f (reference: {ref}) "
           "| KS vs reference | median rot / lin error | status |")
_COLUMNS = 16


def _line(row: IkRow, first: str) -> str:
    t = "-" if row.time_to_feasible is None else f"{row.time_to_feasible:.1f}"
    return (f"| {first} | {row.num_particles} | {_fmt_steps(row.steps_to_feasible)} | "
            f"{_paper(row)} | {t} | {row.gradient_steps} | {row.wall_time:.1f} | "
            f"{row.feasible_fraction:.2f} | {row.restored} | "
            f"{row.check_satisfied_fraction:.2f} | "
            f"{row.within_limits_fraction:.2f} | {row.min_clearance:.3f} | "
            f"{row.alpha_f_mean:.2f} | "
            f"{'-' if row.ks_vs_reference is None else f'{row.ks_vs_reference:.2f}'} | "
            f"{row.median_rotation_error:.2f} rad / {row.median_position_error:.2f} m | "
            f"{row.status} |")


def _reference_mean(report: ArmIkReport) -> str:
    rows = [r for r in report.spread if r.label.startswith("reference")]
    return f"{rows[0].alpha_f_mean:.2f}" if rows else "-"


def format_table(report: ArmIkReport) -> str:
    """Markdown: steps and time until every particle is feasible, beside the paper's."""
    lines = [f"Arm IK (paper V-B), alpha = {report.alpha:g}, budget {report.max_steps} "
             "gradient steps per run. 'steps to all feasible': first outer iteration at "
             "which every particle is feasible to 1e-6 (with a Gauss-Newton restoration: "
             "the run's steps, when every particle is feasible after it).", "",
             _HEADER.format(first="method / formulation", ref=_reference_mean(report)),
             "|" + "---|" * _COLUMNS]
    lines += [_line(r, r.label) for r in report.rows]
    return "\n".join(lines) + "\n"


def format_ablation(report: ArmIkReport) -> str:
    if not report.ablation:
        return ""
    lines = ["Ablation (each row adds one change to the one above, unless it says otherwise)",
             "", _HEADER.format(first="change", ref=_reference_mean(report)),
             "|" + "---|" * _COLUMNS]
    lines += [_line(r, r.label) for r in report.ablation]
    return "\n".join(lines) + "\n"


def format_snopt(snopt: Optional[SnoptReport]) -> str:
    if snopt is None:
        return "SNOPT: not run (or not available)\n"
    return ("| SNOPT solves | success (SNOPT) | pass check @1e-6 | distinct (max dq > "
            f"{snopt.distinct_tolerance:g} rad) | at the target pose (f < 1e-10) | "
            "total time [s] |\n|---|---|---|---|---|---|\n"
            f"| {snopt.num_solves} | {snopt.num_success} | {snopt.num_checked} | "
            f"{snopt.num_distinct} | {snopt.num_at_target} | {snopt.wall_time:.1f} |\n")


# ----------------------------------------------------------------------------------------
# Figure
# ----------------------------------------------------------------------------------------
def _figure_key(report: ArmIkReport) -> Optional[str]:
    keys = [k for k in report.particles if k.startswith("Q/augmented_lagrangian/")]
    if not keys:
        return None
    return sorted(keys, key=lambda k: abs(int(k.rsplit("/", 1)[1]) - 50))[0]


def plot_arm_ik(report: ArmIkReport, problem: ArmIkProblem, path) -> Path:
    """Paper Fig. (IK) style: every particle by rotational and linear distance from the
    target pose, one panel per particle count (Q method, augmented Lagrangian), with the
    reference sampler's draws and the SNOPT solutions; below, the distribution of alpha f
    against the reference's and chi2_3 / 2; last, the four particles farthest from each
    other drawn on the robot."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import chi2

    keys = sorted((k for k in report.particles if k.startswith("Q/augmented_lagrangian/")),
                  key=lambda k: int(k.rsplit("/", 1)[1]))
    ncols = max(len(keys), 4)
    fig = plt.figure(figsize=(3.4 * ncols, 10.0))
    ref = report.reference
    if ref is not None and ref.shape[0] > 2000:
        ref = ref[np.linspace(0, ref.shape[0] - 1, 2000).astype(int)]
    ref_E = None if ref is None else problem.pose_errors(ref)
    ref_af = None if ref is None else np.sort(report.alpha * problem.cost_batch(ref)[0])
    snopt = report.snopt.solutions if report.snopt is not None else None
    grid = np.linspace(0, 12, 200)
    for j, key in enumerate(keys):
        Q = report.particles[key]
        ax = fig.add_subplot(3, ncols, j + 1)
        if ref_E is not None:
            ax.scatter(ref_E[:, 0], ref_E[:, 1], s=3, color="0.75", label="reference")
        E = problem.pose_errors(Q)
        ax.scatter(E[:, 0], E[:, 1], s=12, alpha=0.8, label="SVGD (Q, AL)")
        if snopt is not None and len(snopt):
            S = problem.pose_errors(snopt)
            ax.scatter(S[:, 0], S[:, 1], s=14, marker="x", color="k", alpha=0.6,
                       label="SNOPT solutions")
        ax.set_xlabel("rotation from target [rad]", fontsize=8)
        ax.set_ylabel("distance from target [m]", fontsize=8)
        ax.set_title(f"{key.rsplit('/', 1)[1]} particles", fontsize=9)
        ax.tick_params(labelsize=7)
        if j == 0:
            ax.legend(fontsize=7)
        ax = fig.add_subplot(3, ncols, ncols + j + 1)
        af = np.sort(report.alpha * problem.cost_batch(Q)[0])
        ax.step(af, np.arange(1, af.size + 1) / af.size, where="post", label="SVGD (Q, AL)")
        if ref_af is not None:
            ax.step(ref_af, np.arange(1, ref_af.size + 1) / ref_af.size, where="post",
                    color="0.5", label="reference")
        ax.plot(grid, chi2.cdf(2 * grid, 3), "k:", lw=1, label="chi2_3 / 2")
        ax.set_xlim(0, 12)
        ax.set_xlabel("alpha f", fontsize=8)
        ax.set_ylabel("fraction of particles", fontsize=8)
        ax.tick_params(labelsize=7)
        if j == 0:
            ax.legend(fontsize=7)
    key = _figure_key(report)
    if key is not None:
        Q = report.particles[key]
        for j, idx in enumerate(farthest_points(Q)):
            ax = fig.add_subplot(3, ncols, 2 * ncols + j + 1, projection="3d")
            problem.draw_arm(ax, Q[idx], color=f"C{j}")
            ax.set_xlim(-0.3, 1.0)
            ax.set_ylim(-0.65, 0.65)
            ax.set_zlim(0.0, 1.3)
            err = problem.pose_errors(Q[idx][None])[0]
            ax.set_title(f"{key.rsplit('/', 1)[1]} particles: #{idx} "
                         f"({err[0]:.2f} rad, {err[1]:.2f} m)", fontsize=8)
            ax.tick_params(labelsize=6)
    fig.tight_layout()
    return save_figure(fig, path, dpi=80)


# ----------------------------------------------------------------------------------------
# Command line (discovered by drake_svgd.cli)
# ----------------------------------------------------------------------------------------
def add_arguments(parser) -> None:
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true",
                      help="10 and 20 particles, 300 steps, no ablation, 10 SNOPT solves, "
                           "100 reference steps (about a minute)")
    size.add_argument("--full", action="store_true",
                      help="the paper's sizes (the default): 10/50/100 particles (p: 10/50), "
                           "1000 steps, ablation at 50, 50 SNOPT solves, 600 reference steps")
    parser.add_argument("--particles", type=int, nargs="+", default=None,
                        help="particle counts of the Q method and hybrid (default 10 50 100)")
    parser.add_argument("--p-particles", type=int, nargs="+", default=None,
                        help="particle counts of the p method (default 10 50)")
    parser.add_argument("--ablation-particles", type=int, default=None,
                        help="particle count of the ablation (default 50; 0 skips it)")
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--alpha", type=float, default=DEFAULT_ALPHA)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--snopt-solves", type=int, default=None)
    parser.add_argument("--reference-steps", type=int, default=None,
                        help="random-walk steps per reference chain (0 skips the reference)")
    parser.add_argument("--design", choices=tuple(DESIGNS), default="ours")
    parser.add_argument("--no-meshcat", action="store_true", help="skip the HTML export")
    parser.add_argument("--out", default="results/arm_ik")
    parser.add_argument("--verbose", action="store_true", help="progress bars")


def run_cli(args) -> int:
    quick = args.quick
    counts = args.particles or ([10, 20] if quick else [10, 50, 100])
    p_counts = args.p_particles or ([10, 20] if quick else [10, 50])
    ablation_n = (args.ablation_particles if args.ablation_particles is not None
                  else (0 if quick else 50))
    reference_steps = (args.reference_steps if args.reference_steps is not None
                       else (100 if quick else 600))
    steps = args.max_steps or (300 if quick else 1000)
    num_snopt = args.snopt_solves if args.snopt_solves is not None else (10 if quick else 50)
    print(f"drake-svgd ik: alpha {args.alpha:g}, Q/hybrid at {counts}, p at {p_counts}, "
          f"ablation at {ablation_n}, <= {steps} gradient steps per run, {num_snopt} SNOPT "
          f"solves, design {args.design!r}")
    start = time.perf_counter()
    report = run_arm_ik(particle_counts=counts, p_particle_counts=p_counts,
                        ablation_particles=ablation_n, alpha=args.alpha, max_steps=steps,
                        seed=args.seed, num_snopt=num_snopt, design=args.design,
                        out_dir=args.out, meshcat=not args.no_meshcat, verbose=args.verbose,
                        reference_steps=reference_steps)
    print()
    print(format_table(report))
    print(format_ablation(report))
    print(format_snopt(report.snopt))
    print(format_spread(report.spread, report.alpha))
    print(f"figure: {report.figure}\nmeshcat: {report.meshcat_html}\n"
          f"tables: {args.out}/arm_ik.md, json: {args.out}/arm_ik.json\n"
          f"total {time.perf_counter() - start:.0f} s")
    return 0


# ----------------------------------------------------------------------------------------
# The distribution: an independent reference sampler and spread measures
# ----------------------------------------------------------------------------------------
def reference_samples(problem: ArmIkProblem, starts: np.ndarray, alpha: float,
                      num_steps: int, seed: int = 0, step_size: float = 0.2,
                      burn_in: float = 0.5) -> Tuple[np.ndarray, float]:
    """Samples of the arm target by :func:`~drake_svgd.diagnostics.manifold_random_walk`
    from feasible ``starts``
    (e.g. the SNOPT solutions), the first ``burn_in`` fraction of each chain dropped."""
    def equalities(Z):
        ht, Jt = problem.tilt_residual_batch(Z)
        hz, Jz = problem.height_residual_batch(Z)
        return np.concatenate([ht, hz], axis=1), np.concatenate([Jt, Jz], axis=1)

    def allowed(Z):
        g, _ = problem.clearance_batch(Z)
        return (np.all((Z >= problem.q_lower) & (Z <= problem.q_upper), axis=1)
                & np.all(g <= 0, axis=1))

    # Starts feasible to a solver's tolerance are put on the manifold to the walk's own
    # (1e-10) first; any that then touch an inequality are left out.
    starts = np.asarray(starts, dtype=float)
    starts, ok = project_along_normals(equalities, starts, equalities(starts)[1], 1e-10, 30)
    starts = starts[ok & allowed(starts)]
    if not starts.shape[0]:
        raise ValueError("reference_samples: no start could be put on the manifold")
    samples, acceptance = manifold_random_walk(
        equalities, lambda Z: problem.cost_batch(Z)[0], allowed, starts, alpha, num_steps,
        step_size=step_size, seed=seed)
    keep = samples[int(burn_in * (samples.shape[0] - 1)) + 1:] if num_steps else samples
    return keep.reshape(-1, problem.num_q), acceptance


def pairwise_pose_distances(problem: ArmIkProblem, Q: np.ndarray) -> np.ndarray:
    """‖log(X_WE_i⁻¹ X_WE_j)‖_W over the pairs i < j: the spread of the end-effector poses
    on SE(3) in the cost's own metric (:func:`~drake_svgd.diagnostics.pairwise_se3_distances`)."""
    Q = np.asarray(Q, float)
    if Q.shape[0] < 2:
        return np.zeros(0)
    R, p = problem.end_effector_poses(Q)
    return pairwise_se3_distances(R, p, problem.weights)


@dataclass
class SpreadRow:
    """How the particles are spread, beside the reference sampler's."""
    label: str
    num_samples: int
    alpha_f_mean: float
    alpha_f_quantiles: Tuple[float, float, float]
    ks_vs_reference: Optional[float]
    median_pose_distance: float
    median_rotation_error: float
    median_position_error: float


def spread_row(problem: ArmIkProblem, label: str, Q: np.ndarray, alpha: float,
               reference_alpha_f: Optional[np.ndarray] = None,
               max_pairs_samples: int = 400) -> SpreadRow:
    """alpha f quantiles, KS distance of alpha f to the reference, median pairwise pose
    distance (on at most ``max_pairs_samples`` rows), median distance to the target."""
    from scipy.stats import ks_2samp
    Q = np.asarray(Q, float)
    af = alpha * problem.cost_batch(Q)[0]
    E = problem.pose_errors(Q)
    sub = Q[np.linspace(0, Q.shape[0] - 1, min(Q.shape[0], max_pairs_samples)).astype(int)]
    dist = pairwise_pose_distances(problem, sub)
    ks = (None if reference_alpha_f is None
          else float(ks_2samp(af, reference_alpha_f).statistic))
    q10, q50, q90 = (float(v) for v in np.quantile(af, [0.1, 0.5, 0.9]))
    return SpreadRow(label, int(Q.shape[0]), float(af.mean()), (q10, q50, q90), ks,
                     float(np.median(dist)) if dist.size else 0.0,
                     float(np.median(E[:, 0])), float(np.median(E[:, 1])))


def format_spread(rows: Sequence[SpreadRow], alpha: float) -> str:
    """Markdown table of the spread measures (the reference row first)."""
    if not rows:
        return ""
    lines = [f"Spread of the final particles (alpha = {alpha:g}). Reference: a Metropolis "
             "random walk on the constraint manifold (independent of SVGD). A Gaussian in the "
             "three free twist coordinates would give alpha f ~ chi2_3 / 2 (mean 1.5, median "
             "1.18); KS: Kolmogorov-Smirnov distance of alpha f to the reference's.", "",
             "| particles | n | mean alpha f | alpha f 10/50/90 % | KS vs reference "
             "| median pairwise pose distance | median rot / lin error |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        ks = "-" if r.ks_vs_reference is None else f"{r.ks_vs_reference:.2f}"
        q = "/".join(f"{v:.2f}" for v in r.alpha_f_quantiles)
        lines.append(f"| {r.label} | {r.num_samples} | {r.alpha_f_mean:.2f} | {q} | {ks} | "
                     f"{r.median_pose_distance:.2f} | {r.median_rotation_error:.2f} rad / "
                     f"{r.median_position_error:.2f} m |")
    return "\n".join(lines) + "\n"
